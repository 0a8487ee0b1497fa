"""Bird's-eye pictures of scans (matplotlib, saved to files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rote.geometry.boxes import box_corners


def bev_outline(box) -> np.ndarray:
    """(5, 2) closed outline of one LiDAR box seen from above."""
    c = box_corners(np.asarray(box, np.float64)[None, :7])[0, :4, :2]
    return np.vstack([c, c[:1]])


def save_bev_ppscore(path, points, tau, *, boxes=None, truth=None, title="PP-score") -> Path:
    """Points seen from above, coloured by PP-score; with `truth` (bool per
    point, e.g. mobile-object points) a second panel shows the ground truth.
    `boxes` (K, 7) LiDAR boxes are outlined in both."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(points)
    panels = 2 if truth is not None else 1
    extent = np.ptp(pts[:, :2], axis=0) if len(pts) else np.ones(2)
    wide = extent[0] > 1.5 * extent[1]  # wide scenes: panels stacked
    rows, cols = (panels, 1) if wide else (1, panels)
    fig, axes = plt.subplots(rows, cols, figsize=(12, 4.5 * panels) if wide else (8 * panels, 7), squeeze=False)
    axes = axes.reshape(1, -1)
    ax = axes[0, 0]
    order = np.argsort(-np.asarray(tau))  # low scores drawn last, on top
    sc = ax.scatter(pts[order, 0], pts[order, 1], c=np.asarray(tau)[order], s=0.3, cmap="viridis", vmin=0, vmax=1)
    fig.colorbar(sc, ax=ax, fraction=0.04, label="PP-score (1 = persistent)")
    ax.set_title(title)
    if truth is not None:
        t = np.asarray(truth, bool)
        ax2 = axes[0, 1]
        ax2.scatter(pts[~t, 0], pts[~t, 1], s=0.3, c="0.7")
        ax2.scatter(pts[t, 0], pts[t, 1], s=0.5, c="tab:red")
        ax2.set_title("ground truth: mobile-object points (red)")
    for a in axes[0]:
        if boxes is not None:
            for b in np.asarray(boxes):
                corners = bev_outline(b)
                a.plot(corners[:, 0], corners[:, 1], c="tab:orange", lw=0.8)
        a.set_aspect("equal")
        a.set_xlabel("x (m)")
        a.set_ylabel("y (m)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
