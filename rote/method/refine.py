"""Pseudo-label refinement (docs/method.md §3): Foreground/Background Filtering
(FB-F) with PP-scores and Posterior Filtering (PO-F) with class caps.

>>> from rote.data.detections import load_detections
>>> from rote.method.refine import refine
>>> pseudo = refine(load_detections("result.pkl"), "data/lyft")   # FB-F + PO-F
>>> print(pseudo.report.table())

* :func:`fb_filter` -- FB-F for one scan: a box is kept iff it contains at
  least one point and the `percentile`-th percentile (linear interpolation,
  numpy's default) of its points' PP-scores is <= `threshold`.
* :func:`class_caps` -- k_c = beta * N_c^S / N_scenes^S * N_scenes^T.
* :func:`po_filter` -- the top k_c boxes of each class over the whole set.
* :func:`refine` -- both over a dataset, on a process pool or a Ray cluster,
  with a report of what each step kept and, where the dataset has labels,
  the precision and recall of the pseudo-labels before and after.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rote.data.detections import check_detections, frame_key, num_boxes, select_boxes
from rote.geometry.boxes import as_lidar_boxes, iou_3d, iou_bev
from rote.utils.checks import as_finite, as_real_array

__all__ = [
    "KITTI_COUNTS",
    "KITTI_SCENES",
    "ASSIGNMENTS",
    "ORDERS",
    "CAP_RULES",
    "fb_percentiles",
    "fb_filter",
    "class_caps",
    "po_masks",
    "po_filter",
    "refine",
    "PseudoLabels",
    "RefineReport",
]

# KITTI train split (3,712 scans): ground-truth objects per class (the paper's N_c^S).
KITTI_COUNTS = {"Car": 14357, "Pedestrian": 2207, "Cyclist": 734}
KITTI_SCENES = 3712

ASSIGNMENTS = ("all", "first")
ORDERS = ("reference", "sequential")
CAP_RULES = ("top-k", "reference")
MISSING = ("drop", "keep", "error")

# IoU thresholds of the pseudo-label quality report: KITTI's 3D / BEV sets.
_STRICT = {"car": 0.7, "pedestrian": 0.5, "cyclist": 0.5, "van": 0.7, "truck": 0.7, "person_sitting": 0.5}
_LOOSE = {"car": 0.5, "pedestrian": 0.25, "cyclist": 0.25, "van": 0.5, "truck": 0.5, "person_sitting": 0.25}
OVERLAPS = {"strict": _STRICT, "loose": _LOOSE}
_MIN_IOU = min(_LOOSE.values())


# --------------------------------------------------------------------------- FB-F


def _as_ppscore(ppscore, n: int, name: str = "ppscore") -> np.ndarray:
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


def _as_percentile(percentile) -> float:
    try:
        q = float(percentile)
    except (TypeError, ValueError):
        raise ValueError(f"percentile must be a number in [0, 100], got {percentile!r}") from None
    if not (0.0 <= q <= 100.0):
        raise ValueError(f"percentile must be in [0, 100], got {percentile!r}")
    return q


def _as_threshold(threshold, name: str = "threshold") -> float:
    return as_finite(threshold, name)


def _choice(value, allowed, name):
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def _segment_percentile(values: np.ndarray, seg: np.ndarray, nseg: int, q: float) -> np.ndarray:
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


def _fb_stats(pts: np.ndarray, tau: np.ndarray, b: np.ndarray, q: float, assignment: str, threads: int):
    """(percentiles (B,), points per box (B,)) of validated inputs."""
    from rote import _core

    nb = len(b)
    if nb == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    if assignment == "first":
        owner = _core.points_in_boxes(pts, b, threads)
        inside = owner >= 0
        seg = owner[inside].astype(np.int64)
        return _segment_percentile(tau[inside], seg, nb, q), np.bincount(seg, minlength=nb)
    offsets, idx = _core.box_point_indices(pts, b, threads)
    counts = np.diff(np.asarray(offsets, np.int64))
    seg = np.repeat(np.arange(nb), counts)
    return _segment_percentile(tau[idx], seg, nb, q), counts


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
    tau = _as_ppscore(ppscore, len(pts)).astype(np.float64)
    b = as_lidar_boxes(boxes)
    q = _as_percentile(percentile)
    _choice(assignment, ASSIGNMENTS, "assignment")
    return _fb_stats(pts, tau, b, q, assignment, as_threads(num_threads))[0]


def fb_filter(points, ppscore, boxes, *, percentile=20, threshold=0.5, assignment="all") -> np.ndarray:
    """FB-F for one scan: bool (B,), True for the boxes to keep.

    A box is dropped if it contains no point or if the `percentile`-th
    percentile of its points' PP-scores is larger than `threshold` (docs/method.md
    §3.1; point-in-box test of :func:`rote.geometry.boxes.points_in_boxes`). `points`
    (N, 3+), `ppscore` (N,) in the same point order (NaN raises ValueError),
    `boxes` (B, 7) LiDAR boxes. For ``assignment="first"`` pass the boxes
    sorted by descending score (see :func:`fb_percentiles`).
    """
    thr = _as_threshold(threshold)
    pct = fb_percentiles(points, ppscore, boxes, percentile=percentile, assignment=assignment)
    return ~np.isnan(pct) & (pct <= thr)


# --------------------------------------------------------------------------- PO-F


def _as_count(value, name: str, *, positive: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v < 0 or (positive and v == 0):
        raise ValueError(f"{name} must be a {'positive' if positive else 'non-negative'} finite number, got {value!r}")
    return v


def source_statistics(dataset, split: str | None = "train", classes=("Car", "Pedestrian", "Cyclist")) -> tuple:
    """(counts, scenes) of a labelled source dataset for :func:`class_caps`:
    ground-truth objects per class over the scans of `split`, and the number
    of scans. Use it when the source is not KITTI itself (e.g. the built-in
    kitti-like world), whose per-scan class rates differ from KITTI's."""
    from rote.data import KittiDataset

    ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset, split)
    counts = {c: 0 for c in classes}
    for fid in ds.frame_ids:
        names = ds.labels(fid).names
        for c in classes:
            counts[c] += int(np.count_nonzero(names == c))
    return counts, len(ds.frame_ids)


def class_caps(source_counts=None, source_scenes=None, target_scenes=None, beta=0.333) -> dict:
    """Per-class caps of PO-F (docs/method.md §3.2): ``k_c = int(beta * N_c^S /
    N_scenes^S * N_scenes^T)`` (rounded down, as in the authors' code).

    `source_counts` (class -> number of ground-truth objects in the source
    training set) and `source_scenes` default to KITTI's train split (Car
    14357, Pedestrian 2207, Cyclist 734 over 3712 scans); `target_scenes`
    (the number of target scans that get pseudo-labels) is required.
    """
    if target_scenes is None:
        raise ValueError("target_scenes (the number of target scans) is required")
    if source_counts is None:
        source_counts = KITTI_COUNTS
    if source_scenes is None:
        source_scenes = KITTI_SCENES
    if not isinstance(source_counts, Mapping):
        raise ValueError(f"source_counts must map class names to counts, got {type(source_counts).__name__}")
    n_s = _as_count(source_scenes, "source_scenes", positive=True)
    n_t = _as_count(target_scenes, "target_scenes")
    b = _as_count(beta, "beta")
    caps = {}
    for name, count in source_counts.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"source_counts keys must be class names, got {name!r}")
        c = _as_count(count, f"source_counts[{name!r}]")
        caps[name] = int(b * (c / n_s) * n_t)
    return caps


def _caps_lookup(caps) -> dict:
    if not isinstance(caps, Mapping):
        raise ValueError(f"caps must map class names to counts, got {type(caps).__name__}")
    out = {}
    for name, k in caps.items():
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
            raise ValueError(f"caps[{name!r}] must be a non-negative integer, got {k!r}")
        key = str(name).lower()
        if key in out and out[key] != int(k):
            raise ValueError(f"caps has two entries for class {name!r} (class names are matched ignoring case)")
        out[key] = int(k)
    return out


def _topk_mask(scores: np.ndarray, cls: np.ndarray, eligible: np.ndarray, caps_by_cls: dict, rule: str) -> np.ndarray:
    """Global PO-F mask over concatenated boxes; `cls` holds lower-cased names."""
    keep = np.zeros(len(scores), bool)
    for name in np.unique(cls[eligible]) if eligible.any() else []:
        k = caps_by_cls.get(str(name), 0)
        idx = np.flatnonzero(eligible & (cls == name))
        if rule == "top-k":
            if k > 0:
                order = idx[np.argsort(-scores[idx], kind="stable")]  # ties: earlier scan, earlier box
                keep[order[:k]] = True
        else:  # the authors' rule: score > the (k+1)-th highest score
            s = np.sort(scores[idx])[::-1]
            thr = s[min(k, len(s) - 1)]
            keep[idx[scores[idx] > thr]] = True
    return keep


def po_masks(detections, caps, *, rule: str = "top-k", eligible=None) -> list:
    """PO-F as masks: one bool (N_i,) per scan. `eligible` (optional, one mask
    per scan) restricts which boxes compete for the caps."""
    dets = check_detections(detections)
    _choice(rule, CAP_RULES, "rule")
    caps_by_cls = _caps_lookup(caps)
    counts = [num_boxes(d) for d in dets]
    if not sum(counts):
        return [np.zeros(0, bool) for _ in dets]
    scores = np.concatenate([np.asarray(d["score"], np.float64) for d in dets])
    names = np.char.lower(np.concatenate([d["name"].astype(str) for d in dets]))
    if eligible is None:
        elig = np.ones(len(scores), bool)
    else:
        if len(eligible) != len(dets):
            raise ValueError(f"eligible must have one mask per scan ({len(dets)}), got {len(eligible)}")
        elig = np.concatenate([np.asarray(m, bool).reshape(-1) for m in eligible])
        if len(elig) != len(scores):
            raise ValueError("eligible masks must match the number of boxes of each scan")
    keep = _topk_mask(scores, names, elig, caps_by_cls, rule)
    return np.split(keep, np.cumsum(counts)[:-1])


def po_filter(detections, caps, *, rule: str = "top-k") -> list:
    """PO-F (docs/method.md §3.2): keep the top ``caps[c]`` boxes of each class c by
    score over the whole set of scans (not per scan). Returns new per-scan
    dicts (same scans, same order; every per-box field filtered).

    Class names match `caps` ignoring case; a class missing from `caps`
    keeps no box. `rule`: ``"top-k"`` keeps exactly min(k, n) boxes, ties in
    score broken by scan order, then box order; ``"reference"`` is the
    authors' threshold rule -- keep a box iff its score is strictly above
    the (k+1)-th highest score of its class (so boxes tied at the cap are
    all dropped, and with k >= n the lowest-scoring box goes too).
    """
    dets = check_detections(detections)
    masks = po_masks(dets, caps, rule=rule)
    return [select_boxes(d, m) for d, m in zip(dets, masks)]


# --------------------------------------------------------------------------- the report


def _iou_threshold(name: str, overlap: str) -> float:
    return OVERLAPS[overlap].get(str(name).lower(), OVERLAPS[overlap]["car"])


@dataclass
class RefineReport:
    """What :func:`refine` did, per class.

    `counts[cls][stage]`: boxes at each stage -- ``input`` (detections of the
    scans that get pseudo-labels), ``fbf`` (kept by FB-F alone), ``pof``
    (kept by PO-F alone, on all input boxes), ``final``. `caps[cls]`: k_c.
    `quality[stage][overlap][cls]`: ``tp``, ``det``, ``gt``, ``precision``,
    ``recall`` at the strict / loose IoU thresholds (None without labels).
    """

    settings: dict
    scans: int
    scans_out: int
    scans_without_ppscore: list
    caps: dict
    counts: dict
    no_points: dict
    quality: dict | None
    gt_scans: int
    seconds: float = 0.0
    timings: dict = field(default_factory=dict)

    @property
    def stages(self) -> list:
        out = ["input"]
        if self.settings.get("fbf"):
            out.append("fbf")
        if self.settings.get("pof"):
            out.append("pof")
        return out + ["final"]

    def to_dict(self) -> dict:
        return {
            "settings": self.settings,
            "scans": self.scans,
            "scans_out": self.scans_out,
            "scans_without_ppscore": list(self.scans_without_ppscore),
            "caps": self.caps,
            "counts": self.counts,
            "no_points": self.no_points,
            "quality": self.quality,
            "gt_scans": self.gt_scans,
            "seconds": self.seconds,
            "timings": self.timings,
        }

    def to_json(self, **kwargs) -> str:
        return json.dumps(self.to_dict(), **({"indent": 1} | kwargs))

    def table(self) -> str:
        labels = {"input": "detections", "fbf": "FB-F", "pof": "PO-F", "final": "pseudo-labels"}
        stages = self.stages
        classes = sorted(self.counts)
        s = self.settings
        head = (
            f"refine: {self.scans} scans -> {self.scans_out} with pseudo-labels"
            + (
                f" ({len(self.scans_without_ppscore)} without PP-scores: {s.get('missing_ppscore')})"
                if self.scans_without_ppscore
                else ""
            )
            + f"; FB-F {'on' if s['fbf'] else 'off'}"
            + (f" (p{s['percentile']:g} <= {s['threshold']:g}, {s['assignment']} points)" if s["fbf"] else "")
            + f", PO-F {'on' if s['pof'] else 'off'}"
            + (f" (beta {s['beta']:g}, {s['cap_rule']}, order {s['order']})" if s["pof"] else "")
        )
        lines = [head]
        w = max([len(c) for c in classes] + [8])
        cols = [labels[st] for st in stages]
        lines.append(
            f"  {'class':<{w}}  "
            + "  ".join(f"{c:>13}" for c in cols)
            + ("  " + f"{'cap k_c':>8}" if s["pof"] else "")
            + ("  " + f"{'no points':>9}" if s["fbf"] else "")
        )
        for c in classes:
            row = "  ".join(f"{self.counts[c][st]:>13,}" for st in stages)
            extra = ""
            if s["pof"]:
                extra += f"  {self.caps.get(c, 0):>8,}"
            if s["fbf"]:
                extra += f"  {self.no_points.get(c, 0):>9,}"
            lines.append(f"  {c:<{w}}  {row}{extra}")
        if self.quality is None:
            lines.append("  (no ground truth: precision and recall not computed)")
            return "\n".join(lines)
        lines.append(
            f"  pseudo-label quality vs. ground truth ({self.gt_scans} labelled scans; "
            f"{s['metric'].upper()} IoU, greedy by score):"
        )
        for overlap in ("strict", "loose"):
            thr = "/".join(f"{_iou_threshold(c, overlap):g}" for c in classes)
            lines.append(f"    {overlap} (IoU {thr} for {'/'.join(classes)}):  precision / recall")
            for c in classes:
                parts = []
                for st in stages:
                    q = self.quality[st][overlap].get(c)
                    if q is None:
                        parts.append(f"{'-':>13}")
                        continue
                    p = "-" if q["precision"] is None else f"{100 * q['precision']:.1f}"
                    r = "-" if q["recall"] is None else f"{100 * q['recall']:.1f}"
                    parts.append(f"{p + ' / ' + r:>13}")
                lines.append(f"    {c:<{w}}  " + "  ".join(parts))
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


class PseudoLabels(list):
    """The pseudo-labels of :func:`refine`: a list of per-scan dicts in the
    OpenPCDet layout (save with :func:`rote.data.detections.save_detections`), plus
    `report` (a :class:`RefineReport`) and `decisions`: for every input scan
    (in the detections' order) its ``frame_id`` and, per detection, whether
    FB-F kept it (``fbf``), PO-F on its own kept it (``pof``) and whether it
    became a pseudo-label (``final``); ``fbf`` / ``pof`` are all True when
    that filter is off."""

    report: RefineReport

    def __init__(self, items=(), report: RefineReport | None = None, decisions=None):
        super().__init__(items)
        self.report = report
        self.decisions = decisions if decisions is not None else []


# --------------------------------------------------------------------------- the per-scan job


_STATE: dict = {}


def _init_worker(
    root: str,
    ppscore_dir: str,
    percentile: float,
    assignment: str,
    with_fbf: bool,
    metric: str,
    num_threads: int | None,
) -> None:
    from rote.data import KittiDataset

    _STATE.clear()
    _STATE.update(
        ds=KittiDataset(root),
        ppscore_dir=ppscore_dir,
        percentile=percentile,
        assignment=assignment,
        with_fbf=with_fbf,
        metric=metric,
        threads=num_threads,
    )


def _scan_result(fid: str, boxes: np.ndarray, scores: np.ndarray, names: np.ndarray):
    from rote.data.kitti import read_ppscore
    from rote.utils.checks import as_points, as_threads

    st = _STATE
    ds = st["ds"]
    nb = len(boxes)
    pct = np.full(nb, np.nan)
    npts = np.zeros(nb, np.int64)
    missing = False
    if st["with_fbf"]:
        path = ds.path(st["ppscore_dir"], fid)
        if not path.is_file():
            missing = True
        else:
            pts = as_points(ds.points(fid), str(ds.path("velodyne", fid)))
            tau = read_ppscore(path, len(pts)).astype(np.float64)
            if nb:
                order = np.argsort(-scores, kind="stable")
                b = as_lidar_boxes(boxes[order])
                p, n_in = _fb_stats(pts, tau, b, st["percentile"], st["assignment"], as_threads(st["threads"]))
                pct[order] = p
                npts[order] = n_in
    gt = None
    label = ds.path("label_2", fid)
    if label.is_file():
        gt_boxes, gt_names = ds.boxes(fid)
        gt_names = np.asarray(gt_names).astype(str)
        pairs = []
        if nb and len(gt_boxes):
            iou_fn = iou_3d if st["metric"] == "3d" else iou_bev
            lower_d = np.char.lower(names)
            lower_g = np.char.lower(gt_names)
            for c in np.unique(lower_d):
                di = np.flatnonzero(lower_d == c)
                gi = np.flatnonzero(lower_g == c)
                if not len(gi):
                    continue
                m = iou_fn(boxes[di], gt_boxes[gi], num_threads=1)
                r, k = np.nonzero(m >= _MIN_IOU - 1e-12)
                pairs.append(np.column_stack([di[r], gi[k], m[r, k]]))
        pairs = np.concatenate(pairs) if pairs else np.zeros((0, 3))
        gt = (gt_names, pairs)
    return pct, npts, missing, gt


def _refine_chunk(key: str, frames: list, boxes: list, scores: list, names: list, out: str | None):
    pcts, npts, missing, gt_names, gt_scan, pairs, has_gt = [], [], [], [], [], [], []
    box_off = 0
    gt_off = 0
    for i, (fid, b, s, n) in enumerate(zip(frames, boxes, scores, names)):
        p, c, miss, gt = _scan_result(fid, b, s, n)
        pcts.append(p)
        npts.append(c)
        missing.append(miss)
        has_gt.append(gt is not None)
        if gt is not None:
            g, pr = gt
            gt_names.append(g)
            gt_scan.append(np.full(len(g), i, np.int64))
            if len(pr):
                pr = pr.copy()
                pr[:, 0] += box_off
                pr[:, 1] += gt_off
                pairs.append(pr)
            gt_off += len(g)
        box_off += len(b)
    res = {
        "pct": np.concatenate(pcts) if pcts else np.zeros(0),
        "npts": np.concatenate(npts) if npts else np.zeros(0, np.int64),
        "missing": np.array(missing, bool),
        "has_gt": np.array(has_gt, bool),
        "gt_name": np.concatenate(gt_names) if gt_names else np.zeros(0, "<U10"),
        "gt_scan": np.concatenate(gt_scan) if gt_scan else np.zeros(0, np.int64),
        "pairs": np.concatenate(pairs) if pairs else np.zeros((0, 3)),
    }
    if out is None:
        return res
    import io as _io

    from rote.utils.atomic import atomic_write_bytes

    buf = _io.BytesIO()
    np.savez(buf, **res)
    atomic_write_bytes(out, buf.getvalue())
    return None


def _load_chunk(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:
        raise ValueError(
            f"{path}: unreadable partial result ({type(exc).__name__}: {exc}); delete it to redo its scans"
        ) from None


# --------------------------------------------------------------------------- matching


def _true_positives(
    pairs: np.ndarray, mask: np.ndarray, det_scores: np.ndarray, thr: np.ndarray, det_scan: np.ndarray
) -> np.ndarray:
    """Which boxes (where `mask`) are true positives: greedy matching by
    descending score, each box taking the unmatched ground truth of its
    class with the highest IoU >= its threshold. bool (B,)."""
    tp = np.zeros(len(mask), bool)
    if not len(pairs):
        return tp
    d = pairs[:, 0].astype(np.int64)
    g = pairs[:, 1].astype(np.int64)
    iou = pairs[:, 2]
    sel = mask[d] & (iou >= thr[d] - 1e-12)
    d, g, iou = d[sel], g[sel], iou[sel]
    if not len(d):
        return tp
    # Boxes with a single candidate and ground truths claimed by one box
    # need no search; scans with any contention go through the greedy loop.
    cand_per_det = np.bincount(d, minlength=len(mask))
    contested = cand_per_det[d] > 1
    hard_scans = np.unique(det_scan[d[contested]])
    hard = np.isin(det_scan[d], hard_scans)
    # Simple part: the highest-scoring box of each ground truth wins it.
    ds_, gs_ = d[~hard], g[~hard]
    if len(ds_):
        order = np.lexsort((ds_, -det_scores[ds_], gs_))
        first = np.ones(len(order), bool)
        first[1:] = gs_[order][1:] != gs_[order][:-1]
        tp[ds_[order][first]] = True
    if hard.any():
        dh, gh, ih = d[hard], g[hard], iou[hard]
        order = np.lexsort((gh, -ih, dh, -det_scores[dh]))
        taken = set()
        done = set()
        for j in order.tolist():
            det = int(dh[j])
            if det in done:
                continue
            gt = int(gh[j])
            if gt in taken:
                continue
            taken.add(gt)
            done.add(det)
            tp[det] = True
    return tp


# --------------------------------------------------------------------------- refine


def _digest(frames, boxes, scores, names, settings: dict) -> str:
    h = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    for f, b, s, n in zip(frames, boxes, scores, names):
        h.update(f.encode())
        h.update(np.ascontiguousarray(b, np.float64).tobytes())
        h.update(np.ascontiguousarray(s, np.float64).tobytes())
        h.update("\x00".join(n.tolist()).encode())
    return h.hexdigest()[:16]


def refine(
    detections,
    dataset,
    *,
    fbf=True,
    pof=True,
    beta=0.333,
    percentile=20,
    threshold=0.5,
    order="reference",
    assignment="all",
    caps=None,
    source_counts=None,
    source_scenes=None,
    cap_rule="top-k",
    ppscore_dir="ppscore",
    missing_ppscore="drop",
    metric="3d",
    workers=None,
    backend=None,
    address=None,
    chunk_size=250,
    work_dir=None,
    num_threads=None,
    progress=True,
) -> PseudoLabels:
    """Refine detections on target scans into pseudo-labels (FB-F, PO-F).

    `detections`: per-scan dicts (OpenPCDet ``result.pkl`` layout) or a path
    for :func:`rote.data.detections.load_detections`. `dataset`: a KITTI-layout folder (or
    :class:`rote.data.KittiDataset`) holding ``velodyne/`` and the
    PP-scores ``<ppscore_dir>/NNNNNN.npy`` of ``rote ppscore``; with
    ``label_2/`` the report also gives precision and recall.

    * `fbf`, `percentile`, `threshold`, `assignment`: FB-F (:func:`fb_filter`);
      boxes of a scan are ranked by score for ``assignment="first"``.
    * `pof`, `beta`, `source_counts`, `source_scenes`: PO-F caps
      (:func:`class_caps`; KITTI's statistics by default; N_scenes^T = the
      scans that get pseudo-labels), or explicit `caps`; `cap_rule` as in
      :func:`po_filter`.
    * `order`: ``"reference"`` (the authors' code) -- PO-F ranks all
      detections, and a box is kept iff it passes both PO-F and FB-F;
      ``"sequential"`` -- PO-F ranks only the boxes FB-F kept.
    * `missing_ppscore`: a scan without a PP-score file (e.g. one the
      PP-score job dropped for lack of traversals) is left out of the
      pseudo-labels (``"drop"``, the authors' behaviour), kept with FB-F
      skipped (``"keep"``) or an error (``"error"``). If no scan has one,
      it is always an error.
    * `workers`, `backend` (``"serial"``, ``"process"``, ``"ray"``), `address`
      (a Ray cluster; default a local Ray instance): where FB-F runs;
      `chunk_size` scans per task. With `work_dir`, finished chunks are kept
      there (atomic writes) and a rerun after a crash redoes only the
      unfinished ones.

    Returns :class:`PseudoLabels` (a list of per-scan dicts, every per-box
    field filtered, other keys untouched) with a :class:`RefineReport`.
    """
    from rote.data import KittiDataset
    from rote.data.detections import load_detections
    from rote.utils.parallel import BatchError, Task, run_batch

    t0 = time.perf_counter()
    if isinstance(detections, (str, os.PathLike)):
        detections = load_detections(detections)
    dets = check_detections(detections)
    q = _as_percentile(percentile)
    thr = _as_threshold(threshold)
    _choice(order, ORDERS, "order")
    _choice(assignment, ASSIGNMENTS, "assignment")
    _choice(cap_rule, CAP_RULES, "cap_rule")
    _choice(missing_ppscore, MISSING, "missing_ppscore")
    _choice(metric, ("3d", "bev"), "metric")
    _as_count(beta, "beta")
    if caps is not None:
        _caps_lookup(caps)
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    if not str(ppscore_dir) or Path(str(ppscore_dir)).name != str(ppscore_dir):
        raise ValueError(f"ppscore_dir must be a folder name inside the dataset, got {ppscore_dir!r}")
    ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset)
    fbf, pof = bool(fbf), bool(pof)

    frames = [frame_key(d["frame_id"]) for d in dets]
    absent = [f for f in frames if not ds.path("velodyne", f).is_file()]
    if absent and fbf:
        raise ValueError(
            f"{len(absent)} scan(s) of the detections are not in {ds.data_dir} (first: {absent[0]}, "
            f"no {ds.path('velodyne', absent[0])})"
        )
    if fbf and not ds.has(ppscore_dir):
        raise FileNotFoundError(
            f"{ds.data_dir / ppscore_dir} not found: FB-F needs PP-scores "
            f"(run `rote ppscore {ds.root}`), or refine with fbf=False"
        )
    boxes = [np.asarray(d["boxes_lidar"], np.float64).reshape(-1, 7) for d in dets]
    scores = [np.asarray(d["score"], np.float64).reshape(-1) for d in dets]
    names = [np.asarray(d["name"]).astype(str) for d in dets]
    counts = np.array([len(b) for b in boxes], np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])

    settings = {
        "fbf": fbf,
        "pof": pof,
        "beta": float(beta),
        "percentile": q,
        "threshold": thr,
        "order": order,
        "assignment": assignment,
        "cap_rule": cap_rule,
        "missing_ppscore": missing_ppscore,
        "ppscore_dir": str(ppscore_dir),
        "metric": metric,
        "caps": None if caps is None else {str(k): int(v) for k, v in caps.items()},
        "source_counts": None if source_counts is None else {str(k): float(v) for k, v in dict(source_counts).items()},
        "source_scenes": None if source_scenes is None else float(source_scenes),
    }

    # ---- per-scan work (FB-F percentiles, ground-truth matches) in chunks
    chunks = [list(range(i, min(i + chunk_size, len(dets)))) for i in range(0, len(dets), chunk_size)]
    work = None
    if work_dir is not None:
        job = {k: settings[k] for k in ("fbf", "percentile", "assignment", "ppscore_dir", "metric")}
        job["dataset"] = str(Path(ds.data_dir).resolve())
        job["chunk_size"] = int(chunk_size)
        work = Path(work_dir) / _digest(frames, boxes, scores, names, job)
        work.mkdir(parents=True, exist_ok=True)
    tasks = []
    for ci, idx in enumerate(chunks):
        out = None if work is None else str(work / f"chunk_{ci:06d}.npz")
        tasks.append(
            Task(
                f"chunk {ci}",
                (
                    f"chunk {ci}",
                    [frames[i] for i in idx],
                    [boxes[i] for i in idx],
                    [scores[i] for i in idx],
                    [names[i] for i in idx],
                    out,
                ),
                [out] if out else (),
            )
        )
    if workers is None and backend is None:
        workers = 1 if len(tasks) <= 1 else (os.cpu_count() or 1)
    # One thread per scan call: a scan's point-in-box pass is too small for a
    # parallel region to pay off (parallelism comes from the workers).
    threads = 1 if num_threads is None else num_threads
    results = {}
    tq = time.perf_counter()
    try:
        res = run_batch(
            _refine_chunk,
            tasks,
            workers=workers,
            backend=backend,
            backend_options={"address": address} if address else None,
            initializer=_init_worker,
            initargs=(str(ds.root.resolve()), str(ppscore_dir), q, assignment, fbf, metric, threads),
            desc="refine",
            progress=progress,
            inputs=[ds.path("velodyne", frames[0]), ds.data_dir / ppscore_dir] if fbf and frames else [],
        )
    except BatchError as exc:
        cause = exc.cause
        where = f"; {work} keeps the finished chunks, rerun to resume" if work is not None else ""
        if isinstance(cause, (ValueError, FileNotFoundError)):
            raise type(cause)(f"{cause}{where}") from exc
        raise
    for t in tasks:
        results[t.key] = _load_chunk(Path(t.outputs[0])) if t.outputs else res.results[t.key]
    t_scan = time.perf_counter() - tq

    def cat(key, empty):
        parts = [results[t.key][key] for t in tasks]
        return np.concatenate(parts) if parts else empty

    pct = cat("pct", np.zeros(0))
    missing = cat("missing", np.zeros(0, bool))
    has_gt = cat("has_gt", np.zeros(0, bool))
    # Ground truth and matches with global indices.
    gt_names, gt_scan, pairs = [], [], []
    gt_off = 0
    for ci, t in enumerate(tasks):
        r = results[t.key]
        first_scan = chunks[ci][0]
        gt_names.append(r["gt_name"].astype(str))
        gt_scan.append(r["gt_scan"] + first_scan)
        if len(r["pairs"]):
            p = r["pairs"].copy()
            p[:, 0] += offsets[first_scan]
            p[:, 1] += gt_off
            pairs.append(p)
        gt_off += len(r["gt_name"])
    gt_names = np.concatenate(gt_names) if gt_names else np.zeros(0, "<U10")
    gt_scan = np.concatenate(gt_scan) if gt_scan else np.zeros(0, np.int64)
    pairs = np.concatenate(pairs) if pairs else np.zeros((0, 3))

    # ---- scans without PP-scores
    no_pp = [frames[i] for i in np.flatnonzero(missing)]
    if fbf and no_pp:
        if len(no_pp) == len(frames):
            raise FileNotFoundError(
                f"none of the {len(frames)} scans has PP-scores in {ds.data_dir / ppscore_dir} "
                f"(first expected: {ds.path(ppscore_dir, frames[0])}); run `rote ppscore {ds.root}`"
            )
        if missing_ppscore == "error":
            raise ValueError(
                f"{len(no_pp)} of {len(frames)} scans have no PP-score file (first: "
                f"{ds.path(ppscore_dir, no_pp[0])}); use missing_ppscore='drop' or 'keep'"
            )
    scan_out = ~missing if (fbf and missing_ppscore == "drop") else np.ones(len(frames), bool)
    box_scan = np.repeat(np.arange(len(frames)), counts)
    box_in = scan_out[box_scan]
    all_scores = np.concatenate(scores) if len(frames) else np.zeros(0)
    all_names = np.concatenate(names) if len(frames) else np.zeros(0, "<U10")
    lower = np.char.lower(all_names) if len(all_names) else all_names

    # ---- FB-F
    if fbf:
        fb_keep = ~np.isnan(pct) & (pct <= thr)
        fb_keep |= missing[box_scan]  # only reached with missing_ppscore="keep" (or their scans are out)
    else:
        fb_keep = np.ones(len(all_scores), bool)
    fb_keep &= box_in

    # ---- PO-F
    n_target = int(scan_out.sum())
    if caps is None:
        caps_used = class_caps(source_counts, source_scenes, n_target, beta)
    else:
        caps_used = {str(k): int(v) for k, v in caps.items()}
    caps_by_cls = _caps_lookup(caps_used)
    if pof:
        po_alone = _topk_mask(all_scores, lower, box_in, caps_by_cls, cap_rule)
        po_keep = po_alone if order == "reference" else _topk_mask(all_scores, lower, fb_keep, caps_by_cls, cap_rule)
        final = fb_keep & po_keep
    else:
        po_alone = box_in.copy()
        final = fb_keep.copy()

    # ---- report
    stage_masks = {"input": box_in, "final": final}
    if fbf:
        stage_masks["fbf"] = fb_keep
    if pof:
        stage_masks["pof"] = po_alone
    classes = sorted(set(all_names[box_in].tolist()))
    counts_rep = {c: {st: int((m & (all_names == c)).sum()) for st, m in stage_masks.items()} for c in classes}
    no_points = (
        {c: int((box_in & (all_names == c) & np.isnan(pct) & ~missing[box_scan]).sum()) for c in classes} if fbf else {}
    )
    quality = None
    gt_scans = int((has_gt & scan_out).sum())
    if gt_scans:
        gt_in = scan_out[gt_scan] if len(gt_scan) else np.zeros(0, bool)
        gt_in &= has_gt[gt_scan] if len(gt_scan) else gt_in
        gt_lower = np.char.lower(gt_names) if len(gt_names) else gt_names
        in_scan_pairs = pairs
        if len(pairs):
            in_scan_pairs = pairs[box_in[pairs[:, 0].astype(np.int64)] & has_gt[box_scan[pairs[:, 0].astype(np.int64)]]]
        det_gt = box_in & has_gt[box_scan]
        uniq, inv = np.unique(lower, return_inverse=True)
        thr_boxes = {
            ov: np.array([_iou_threshold(c, ov) for c in uniq], np.float64)[inv.reshape(-1)]
            for ov in ("strict", "loose")
        }
        quality = {}
        for st, m in stage_masks.items():
            quality[st] = {}
            for overlap in ("strict", "loose"):
                thr_box = thr_boxes[overlap]
                tp = _true_positives(in_scan_pairs, m & det_gt, all_scores, thr_box, box_scan)
                row = {}
                for c in classes:
                    lc = c.lower()
                    n_det = int((m & det_gt & (all_names == c)).sum())
                    n_gt = int((gt_in & (gt_lower == lc)).sum()) if len(gt_lower) else 0
                    n_tp = int((tp & (all_names == c)).sum())
                    row[c] = {
                        "tp": n_tp,
                        "det": n_det,
                        "gt": n_gt,
                        "precision": n_tp / n_det if n_det else None,
                        "recall": n_tp / n_gt if n_gt else None,
                    }
                quality[st][overlap] = row

    # ---- pseudo-labels
    out = []
    for i, d in enumerate(dets):
        if not scan_out[i]:
            continue
        out.append(select_boxes(d, final[offsets[i] : offsets[i + 1]]))
    decisions = [
        {
            "frame_id": d["frame_id"],
            "fbf": fb_keep[offsets[i] : offsets[i + 1]].copy(),
            "pof": po_alone[offsets[i] : offsets[i + 1]].copy(),
            "final": final[offsets[i] : offsets[i + 1]].copy(),
        }
        for i, d in enumerate(dets)
    ]
    report = RefineReport(
        settings=settings,
        scans=len(frames),
        scans_out=n_target,
        scans_without_ppscore=no_pp,
        caps={k: int(v) for k, v in caps_used.items()},
        counts=counts_rep,
        no_points=no_points,
        quality=quality,
        gt_scans=gt_scans,
        seconds=time.perf_counter() - t0,
        timings={"scans_s": t_scan},
    )
    if work is not None:
        report.timings["chunks_resumed"] = len(res.skipped)
        report.timings["chunks_computed"] = len(res.ran)
    if res.nodes:  # the Ray nodes the chunks ran on
        report.timings["ray_nodes"] = len(set(res.nodes.values()))
    return PseudoLabels(out, report, decisions)
