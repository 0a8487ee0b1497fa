"""The figures of the report of `rote demo` (``OUT/figures/``): AP over the
self-training rounds (Figure 3), precision-recall curves (Figure 4), two
target scans from above (detections; what the filters kept) and the time
of each stage."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rote.adapt import load_decisions
from rote.apps.demo.stages import adapt_run
from rote.apps.report.collect import CLASSES, RUN_LABELS, STRICT_BEV, ReportData
from rote.utils.atomic import atomic_open


def draw_figures(data: ReportData, figs: Path) -> dict:
    """Every figure of the report into `figs`: {name: path} of those drawn
    (the bird's-eye views need PP-scores of the scans)."""
    base = {
        "No Adaptation": {c: data.ap080("no_adaptation", c) for c in CLASSES},
        "In Domain": {c: data.ap080("in_domain", c) for c in CLASSES},
        "SN": {c: data.ap080("sn", c) for c in CLASSES},
    }
    drawn = {
        "rounds": plot_rounds(data.curves, base, figs / "rounds.png"),
        "pr_curves": plot_pr(data.pr, figs / "pr_curves.png"),
        "detections": draw_bev_detections(data, figs / "bev_detections.png"),
        "filters": draw_bev_filters(data, figs / "bev_filters.png"),
        "stage_times": plot_times(data.records, figs / "stage_times.png"),
    }
    return {name: path for name, path in drawn.items() if path is not None}


def draw_bev_detections(data: ReportData, path: Path) -> Path | None:
    """The target val scan with the most objects, with No Adaptation's and
    Rote-DA's detections; None where no val scan has PP-scores."""
    val, scores = data.val, data.pp_data / "ppscore"
    val_pp = [f for f in val.frame_ids if (scores / f"{f}.npy").is_file()]
    if not val_pp:
        return None
    fid = pick_scan(val, val_pp)
    tau = np.load(scores / f"{fid}.npy")
    gt, _ = val.boxes(fid, CLASSES)
    shown = {}
    for label, st in (("No Adaptation", "no_adaptation"), ("Rote-DA", "adapt-rote-da")):
        dets = data.val_dets(st)
        shown[label] = next(d for d in dets if str(d["frame_id"]) == fid)
    return plot_detections(val, fid, tau, gt, shown, path, 0.3)


def draw_bev_filters(data: ReportData, path: Path) -> Path | None:
    """Rote-DA's round 1 on a target train scan: the run's own decisions
    (filters.npz of rote.adapt), what FB-F and PO-F kept of the source
    model's detections, nothing recomputed; None without them."""
    from rote.data.detections import load_detections

    r1 = adapt_run(data.folders["adapt-rote-da"]).round(1)
    if not r1.filters.is_file():
        return None
    train, scores = data.train, data.pp_data / "ppscore"
    decided = load_decisions(r1.filters)
    dets1 = [
        d
        for d in load_detections(r1.detections)
        if str(d["frame_id"]) in decided and (scores / f"{d['frame_id']}.npy").is_file()
    ]
    if not dets1:
        return None
    fid = pick_scan(train, [str(d["frame_id"]) for d in dets1])
    det = next(d for d in dets1 if str(d["frame_id"]) == fid)
    tau = np.load(scores / f"{fid}.npy")
    gt, _ = train.boxes(fid, CLASSES)
    return plot_filters(train, det, tau, decided[fid]["fbf"], decided[fid]["pof"], gt, path)


def pick_scan(ds, frame_ids):
    """The scan with the most labelled objects (ties: the first)."""
    best, best_n = frame_ids[0], -1
    for f in frame_ids:
        _, names = ds.boxes(f)
        n = len(set(names) & set(CLASSES)) * 100 + len(names)  # prefer scans showing every class
        if n > best_n:
            best, best_n = f, n
    return best


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    _plt().close(fig)
    return path


def plot_rounds(curves: dict, baselines: dict, path: Path) -> Path:
    """Figure 3: AP_BEV (strict, 0-80 m) per round for each run, one panel per class."""
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(1, len(CLASSES), figsize=(5 * len(CLASSES), 4), squeeze=False)
    for ax, c in zip(axes[0], CLASSES):
        for run, recs in curves.items():
            ax.plot(
                [r["round"] for r in recs],
                [r["ap_bev_r40_strict"][c]["0-80"] for r in recs],
                "o-",
                label=RUN_LABELS.get(run, run),
                lw=2 if run == "rote-da" else 1,
            )
        for (label, v), style in zip(baselines.items(), ("k--", "k:", "k-.")):
            if v is not None and v.get(c) is not None:
                ax.axhline(v[c], ls=style[1:], c="k", lw=1, label=label)
        ax.set_title(c)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("self-training round (0 = source model)")
        ax.set_ylabel("AP_BEV R40, strict IoU, 0-80 m (%)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_pr(results: dict, path: Path) -> Path:
    """Figure 4: precision-recall curves (AP_BEV, strict IoU, 0-80 m) of the ablated variants."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(CLASSES), figsize=(5 * len(CLASSES), 4), squeeze=False)
    for ax, c in zip(axes[0], CLASSES):
        for label, res in results.items():
            cur = res.curve("bev", c, "0-80", overlap="strict")
            rec, prec = np.asarray(cur["recall"]), np.asarray(cur["precision"])
            keep = rec > 0
            ax.plot(rec[keep], prec[keep], label=label, lw=2 if label == "Rote-DA" else 1)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{c} (BEV IoU {STRICT_BEV[c]:g}, 0-80 m)")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _bev_axes(ax, points, tau, title):
    keep = (points[:, 0] > 0) & (points[:, 0] < 80) & (np.abs(points[:, 1]) < 40)
    p, t = points[keep], tau[keep]
    order = np.argsort(-t)
    sc = ax.scatter(p[order, 0], p[order, 1], c=t[order], s=0.4, cmap="viridis", vmin=0, vmax=1)
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return sc


def _boxes(ax, boxes, color, label, ls="-"):
    from rote.apps.plots import bev_outline

    for i, b in enumerate(np.asarray(boxes).reshape(-1, 7)):
        c = bev_outline(b)
        ax.plot(c[:, 0], c[:, 1], c=color, lw=1.1, ls=ls, label=label if i == 0 else None)


def plot_detections(ds, fid, tau, gt, dets: dict, path: Path, min_score: float) -> Path:
    """A target val scan from above, coloured by PP-score, with the ground
    truth and each method's detections (score >= min_score)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 8))
    sc = _bev_axes(
        ax,
        ds.points(fid),
        tau,
        f"target val scan {fid}: points by PP-score; boxes: ground truth and detections (score >= {min_score:g})",
    )
    _boxes(ax, gt, "limegreen", "ground truth")
    for (label, d), color in zip(dets.items(), ("gold", "cyan", "orange", "red")):
        s = np.asarray(d["score"])
        _boxes(ax, np.asarray(d["boxes_lidar"])[s >= min_score], color, label, ls="--")
    fig.colorbar(sc, ax=ax, fraction=0.04, label="PP-score (1 = persistent)")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def plot_filters(ds, det: dict, tau, fb_keep, po_keep, gt, path: Path) -> Path:
    """A target train scan: round 1's detections split by what FB-F and
    PO-F did to them."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 8))
    sc = _bev_axes(
        ax,
        ds.points(str(det["frame_id"])),
        tau,
        f"target train scan {det['frame_id']}: round-1 detections through the filters",
    )
    boxes = np.asarray(det["boxes_lidar"]).reshape(-1, 7)
    _boxes(ax, gt, "limegreen", "ground truth")
    _boxes(ax, boxes[fb_keep & po_keep], "cyan", "kept (pseudo-label)")
    _boxes(ax, boxes[~fb_keep], "red", "removed by FB-F", ls="--")
    _boxes(ax, boxes[fb_keep & ~po_keep], "orange", "removed by PO-F only", ls=":")
    fig.colorbar(sc, ax=ax, fraction=0.04, label="PP-score (1 = persistent)")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def plot_times(records: dict, path: Path) -> Path:
    plt = _plt()
    names = list(records)
    wall = [records[n]["wall_s"] / 60 for n in names]
    cpu = [records[n]["cpu_s"] / 60 for n in names]
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(names) + 1.5))
    y = np.arange(len(names))
    ax.barh(y - 0.2, wall, 0.4, label="wall")
    ax.barh(y + 0.2, cpu, 0.4, label="CPU")
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlabel("minutes")
    ax.legend()
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return _save(fig, path)
