"""Distance-matched AP, nuScenes / Ithaca365 style (docs/method.md §6.3).

Per class, detections over the whole set are taken by descending score; each
takes the nearest unmatched ground truth of its class in the same scan (BEV
distance of the box centres) and is a true positive if that distance is below
the threshold. AP is the mean of max(precision - 0.1, 0) / 0.9 over the
recall grid 0.11, 0.12, ..., 1.00 (precision linearly interpolated over
recall, 0 past the largest recall reached). A range keeps the boxes whose
centre lies at a BEV distance lo <= d < hi from the sensor (both sides).

>>> from rote.eval import distance
>>> res = distance.evaluate(gt, dt, ["Car", "Pedestrian"])
>>> res.ap("Car", 2.0, (0, 80)), res.map((0, 80))

Per-scan dicts: ``name`` and ``boxes_lidar`` (N, 7+; only x and y are used)
and, for detections, ``score``. AP values are fractions in [0, 1]; a class
with no ground truth (or no detection) in a range has AP 0.
"""

from __future__ import annotations

import json
import math

import numpy as np

from rote import _core
from rote.eval._annos import check_pair, collect
from rote.eval.kitti import as_ranges, range_label, render_table
from rote.utils.checks import as_threads

__all__ = ["evaluate", "DistanceResult"]

_MIN_RECALL = 0.1
_MIN_PRECISION = 0.1
_RECALL_GRID = np.linspace(0.0, 1.0, 101)


def _ap_from_matches(matched: np.ndarray, scores: np.ndarray, npos: int) -> float:
    if npos == 0 or matched.size == 0 or not matched.any():
        return 0.0
    idx = np.arange(len(scores))
    order = np.lexsort((-idx, -scores))  # descending score; ties: the later box first
    hit = matched[order].astype(np.float64)
    tp = np.cumsum(hit)
    fp = np.cumsum(1.0 - hit)
    prec = tp / (tp + fp)
    rec = tp / float(npos)
    prec_grid = np.interp(_RECALL_GRID, rec, prec, right=0)
    p = prec_grid[round(100 * _MIN_RECALL) + 1 :] - _MIN_PRECISION
    p[p < 0] = 0
    # mean(0.9) / 0.9 can round to 1 + 4e-16: keep the documented [0, 1].
    return min(1.0, float(np.mean(p)) / (1.0 - _MIN_PRECISION))


def _as_thresholds(thresholds):
    try:
        out = [float(t) for t in thresholds]
    except (TypeError, ValueError):
        raise ValueError(f"thresholds must be a sequence of distances in metres, got {thresholds!r}") from None
    if not out:
        raise ValueError("thresholds is empty")
    if not all(math.isfinite(t) and t > 0 for t in out):
        raise ValueError(f"thresholds must be positive finite distances, got {out}")
    return list(dict.fromkeys(out))


def _as_class_names(classes):
    if isinstance(classes, str):
        classes = (classes,)
    try:
        names = [str(c) for c in classes]
    except TypeError:
        raise ValueError(f"classes must be a sequence of class names, got {classes!r}") from None
    if not names:
        raise ValueError("classes is empty")
    return list(dict.fromkeys(names))


class DistanceResult:
    """AP per class, distance threshold and range (fractions in [0, 1])."""

    def __init__(self, classes, thresholds, ranges, ap, num_gt):
        self.classes = classes
        self.thresholds = thresholds
        self.ranges = ranges
        self.groups = [range_label(r) for r in ranges]
        self._ap = ap  # (class lower, threshold, range label) -> AP
        self._num_gt = num_gt

    def _cls(self, cls):
        key = str(cls).lower()
        for c in self.classes:
            if c.lower() == key:
                return key
        raise ValueError(f"class {cls!r} was not evaluated (evaluated: {', '.join(self.classes)})")

    def _threshold(self, threshold):
        try:
            t = float(threshold)
        except (TypeError, ValueError):
            raise ValueError(f"threshold must be a number, got {threshold!r}") from None
        for x in self.thresholds:
            if math.isclose(x, t, rel_tol=1e-9, abs_tol=1e-12):
                return x
        raise ValueError(f"threshold {threshold!r} was not evaluated (evaluated: {self.thresholds})")

    def _range(self, rng):
        if isinstance(rng, str):
            label = rng
        else:
            try:
                lo, hi = rng
                label = range_label((float(lo), float(hi)))
            except (TypeError, ValueError):
                raise ValueError(f"range must be a (lo, hi) pair or a label like '0-30', got {rng!r}") from None
        if label not in self.groups:
            raise ValueError(f"range {rng!r} was not evaluated (evaluated: {', '.join(self.groups)})")
        return label

    def ap(self, cls, threshold, range) -> float:  # noqa: A002 (pinned name)
        """AP of one class at one distance threshold (m) in one range."""
        return self._ap[(self._cls(cls), self._threshold(threshold), self._range(range))]

    def map(self, range) -> float:  # noqa: A002 (pinned name)
        """Mean over classes of the mean over thresholds."""
        label = self._range(range)
        return float(np.mean([[self._ap[(c.lower(), t, label)] for t in self.thresholds] for c in self.classes]))

    def num_gt(self, cls, range) -> int:  # noqa: A002
        return self._num_gt[(self._cls(cls), self._range(range))]

    def to_dict(self) -> dict:
        return {
            "metric": "distance",
            "classes": self.classes,
            "thresholds": self.thresholds,
            "ranges": self.groups,
            "range_bounds": [list(r) for r in self.ranges],
            "ap": {
                c: {f"{t:g}": {g: self._ap[(c.lower(), t, g)] for g in self.groups} for t in self.thresholds}
                for c in self.classes
            },
            "map": {g: self.map(g) for g in self.groups},
            "num_gt": {c: {g: self._num_gt[(c.lower(), g)] for g in self.groups} for c in self.classes},
        }

    def to_json(self, **kwargs) -> str:
        return json.dumps(self.to_dict(), **kwargs)

    def table(self, *, fmt="text", digits=1) -> str:
        """Classes x ranges (plus the mean over classes), one row per
        threshold and the mean over thresholds; values in percent."""
        cols = [c.lower() for c in self.classes] + ["mean"]
        rows = []
        for t in self.thresholds + [None]:
            vals = {}
            for g in self.groups:
                ts = self.thresholds if t is None else [t]
                for c in self.classes:
                    vals[(c.lower(), g)] = 100 * float(np.mean([self._ap[(c.lower(), x, g)] for x in ts]))
                vals[("mean", g)] = float(np.mean([vals[(c.lower(), g)] for c in self.classes]))
            rows.append(("AP mean over thresholds" if t is None else f"AP @{t:g} m", vals))
        title = "Distance-matched AP (%) by range (m); column 'mean' = mAP over classes"
        return render_table(title, cols, self.classes + ["mean"], self.groups, rows, fmt, digits)

    def __str__(self) -> str:
        return self.table()


def evaluate(
    gt,
    dt,
    classes,
    thresholds=(0.5, 1, 2, 4),
    ranges=((0, 30), (30, 50), (50, 80), (0, 80)),
    *,
    num_threads: int | None = None,
) -> DistanceResult:
    """Distance-matched AP of each class at each threshold and range."""
    check_pair(gt, dt)
    names = _as_class_names(classes)
    ths = _as_thresholds(thresholds)
    rs = as_ranges(ranges)
    threads = as_threads(num_threads)
    g = collect(gt, "gt", ["boxes_lidar"])
    d = collect(dt, "dt", ["boxes_lidar", "score"])
    S = len(g.counts)
    g_scan = np.repeat(np.arange(S), g.counts)
    d_scan = np.repeat(np.arange(S), d.counts)
    g_xy = np.ascontiguousarray(g["boxes_lidar"][:, :2])
    d_xy = np.ascontiguousarray(d["boxes_lidar"][:, :2])
    g_dist = np.hypot(g_xy[:, 0], g_xy[:, 1])
    d_dist = np.hypot(d_xy[:, 0], d_xy[:, 1])
    ap, num_gt = {}, {}
    for c in names:
        key = c.lower()
        for lo, hi in rs:
            label = range_label((lo, hi))
            gm = (g.names == key) & (g_dist >= lo) & (g_dist < hi)
            dm = (d.names == key) & (d_dist >= lo) & (d_dist < hi)
            npos = int(gm.sum())
            num_gt[(key, label)] = npos
            gc = np.bincount(g_scan[gm], minlength=S).astype(np.int64)
            dc = np.bincount(d_scan[dm], minlength=S).astype(np.int64)
            scores = np.ascontiguousarray(d["score"][dm])
            for t in ths:
                if npos == 0 or scores.size == 0:
                    ap[(key, t, label)] = 0.0
                    continue
                matched = _core.eval_distance_match(
                    np.ascontiguousarray(g_xy[gm]), np.ascontiguousarray(d_xy[dm]), gc, dc, scores, t, threads
                )
                ap[(key, t, label)] = _ap_from_matches(matched, scores, npos)
    return DistanceResult(names, ths, rs, ap, num_gt)
