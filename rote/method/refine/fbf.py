"""Foreground/Background Filtering (FB-F, docs/method.md §3.1): a box is kept
iff it contains at least one point and the `percentile`-th percentile of its
points' PP-scores is <= `threshold`.

* :func:`fb_percentiles` -- that percentile for each box of one scan.
* :func:`fb_filter` -- the FB-F decision for each box of one scan.

:func:`fb_stats` (validated inputs; also the points per box) is what
:func:`rote.method.refine.refine` runs on every scan of a dataset.
"""

from __future__ import annotations

import numpy as np

from rote.geometry.boxes import as_lidar_boxes
from rote.utils.checks import as_choice, as_finite, as_real_array

__all__ = ["ASSIGNMENTS", "fb_percentiles", "fb_filter"]

ASSIGNMENTS = ("all", "first")


# --------------------------------------------------------------------------- input checks


def as_ppscore(ppscore, n: int, name: str = "ppscore") -> np.ndarray:
    """`ppscore` as a real (n,) array, one finite PP-score per point, or a ValueError."""
    tau = as_real_array(ppscore, name)
    if tau.ndim != 1 or tau.shape[0] != n:
        raise ValueError(f"{name} must have shape ({n},), one PP-score per point, got {tau.shape}")
    bad = ~np.isfinite(tau)
    if bad.any():
        raise ValueError(
            f"{name} has {int(bad.sum())} non-finite PP-score(s) (NaN or inf), first at point "
            f"{int(np.flatnonzero(bad)[0])}; PP-scores of scans with fewer than 2 other traversals "
            "are undefined -- recompute them with `rote ppscore`, which drops such scans"
        )
    return tau


def as_percentile(percentile) -> float:
    """`percentile` as a float in [0, 100], or a ValueError."""
    try:
        q = float(percentile)
    except (TypeError, ValueError):
        raise ValueError(f"percentile must be a number in [0, 100], got {percentile!r}") from None
    if not (0.0 <= q <= 100.0):
        raise ValueError(f"percentile must be in [0, 100], got {percentile!r}")
    return q


def as_threshold(threshold, name: str = "threshold") -> float:
    """`threshold` as a finite float, or a ValueError."""
    return as_finite(threshold, name)


# --------------------------------------------------------------------------- percentiles


def segment_percentile(values: np.ndarray, seg: np.ndarray, nseg: int, q: float) -> np.ndarray:
    """The q-th percentile of `values` in each segment id 0..nseg-1 (NaN for an
    empty segment), with numpy's linear interpolation, same arithmetic."""
    out = np.full(nseg, np.nan)
    if not len(values):
        return out
    order = np.lexsort((values, seg))
    v = values[order]
    counts = np.bincount(seg, minlength=nseg)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    has = counts > 0
    n = counts[has]
    virt = (n - 1) * (q / 100.0)
    lo = np.floor(virt)
    gamma = virt - lo
    lo = lo.astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    a = v[starts[has] + lo]
    b = v[starts[has] + hi]
    diff = b - a
    res = a + diff * gamma
    upper = gamma >= 0.5
    res[upper] = (b - diff * (1 - gamma))[upper]
    out[has] = res
    return out


def fb_stats(pts: np.ndarray, tau: np.ndarray, b: np.ndarray, q: float, assignment: str, threads: int):
    """(percentiles (B,), points per box (B,)) of validated inputs."""
    from rote import _core

    nb = len(b)
    if nb == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    if assignment == "first":
        owner = _core.points_in_boxes(pts, b, threads)
        inside = owner >= 0
        seg = owner[inside].astype(np.int64)
        return segment_percentile(tau[inside], seg, nb, q), np.bincount(seg, minlength=nb)
    offsets, idx = _core.box_point_indices(pts, b, threads)
    counts = np.diff(np.asarray(offsets, np.int64))
    seg = np.repeat(np.arange(nb), counts)
    return segment_percentile(tau[idx], seg, nb, q), counts


# --------------------------------------------------------------------------- one scan


def fb_percentiles(
    points, ppscore, boxes, *, percentile=20, assignment: str = "all", num_threads: int | None = None
) -> np.ndarray:
    """The `percentile`-th percentile of the PP-scores of the points in each
    box: float64 (B,), NaN for a box with no point.

    `assignment`: ``"all"`` -- every box sees every point inside it
    (overlapping boxes share points, :func:`rote.geometry.boxes.box_point_indices`);
    ``"first"`` -- each point counts only for the first box (in the given
    order) that contains it (:func:`rote.geometry.boxes.points_in_boxes`), as in the
    authors' code, where boxes come sorted by descending score.
    """
    from rote.utils.checks import as_points, as_threads

    pts = as_points(points)
    tau = as_ppscore(ppscore, len(pts)).astype(np.float64)
    b = as_lidar_boxes(boxes)
    q = as_percentile(percentile)
    as_choice(assignment, ASSIGNMENTS, "assignment")
    return fb_stats(pts, tau, b, q, assignment, as_threads(num_threads))[0]


def fb_filter(points, ppscore, boxes, *, percentile=20, threshold=0.5, assignment="all") -> np.ndarray:
    """FB-F for one scan: bool (B,), True for the boxes to keep.

    A box is dropped if it contains no point or if the `percentile`-th
    percentile of its points' PP-scores is larger than `threshold` (docs/method.md
    §3.1; point-in-box test of :func:`rote.geometry.boxes.points_in_boxes`). `points`
    (N, 3+), `ppscore` (N,) in the same point order (NaN raises ValueError),
    `boxes` (B, 7) LiDAR boxes. For ``assignment="first"`` pass the boxes
    sorted by descending score (see :func:`fb_percentiles`).
    """
    thr = as_threshold(threshold)
    pct = fb_percentiles(points, ppscore, boxes, percentile=percentile, assignment=assignment)
    return ~np.isnan(pct) & (pct <= thr)
