"""The quality report of :func:`rote.method.refine.refine`: what each step
kept (:class:`RefineReport`, its table), the pseudo-labels with it
(:class:`PseudoLabels`), and the precision and recall of the pseudo-labels
against ground truth, from a greedy matcher of its own (by descending score,
at KITTI's strict / loose IoU thresholds, :data:`OVERLAPS`).

* :func:`match_candidates` -- one scan's candidate matches (detection,
  ground truth, IoU) at the lowest threshold; the per-scan part, which runs
  on the workers.
* :func:`true_positives` -- the greedy matching over all scans.
* :func:`pseudo_label_quality` -- the report's precision and recall.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from rote.eval.kitti import OVERLAPS as KITTI_OVERLAPS
from rote.geometry.boxes import iou_3d, iou_bev

__all__ = ["OVERLAPS", "RefineReport", "PseudoLabels"]

# IoU thresholds of the pseudo-label quality report: KITTI's 3D / BEV sets
# (the same for both metrics), defined once in rote.eval.kitti.
OVERLAPS = {overlap: KITTI_OVERLAPS[overlap]["3d"] for overlap in ("strict", "loose")}
LOOSE = OVERLAPS["loose"]
MIN_IOU = min(LOOSE.values())


def iou_threshold(name: str, overlap: str) -> float:
    """The IoU a box of class `name` needs to match at `overlap` ("strict" or "loose"); a car's for other classes."""
    return OVERLAPS[overlap].get(str(name).lower(), OVERLAPS[overlap]["car"])


# --------------------------------------------------------------------------- the report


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
            thr = "/".join(f"{iou_threshold(c, overlap):g}" for c in classes)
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


# --------------------------------------------------------------------------- matching


def match_candidates(boxes: np.ndarray, names: np.ndarray, gt_boxes: np.ndarray, gt_names, metric: str) -> np.ndarray:
    """One scan's candidate matches: float64 (K, 3) rows (detection, ground
    truth, IoU) for every pair of the same class (ignoring case) with an IoU
    (3D, or BEV for `metric` ``"bev"``) of at least :data:`MIN_IOU`."""
    pairs = []
    if len(boxes) and len(gt_boxes):
        iou_fn = iou_3d if metric == "3d" else iou_bev
        lower_d = np.char.lower(names)
        lower_g = np.char.lower(gt_names)
        for c in np.unique(lower_d):
            di = np.flatnonzero(lower_d == c)
            gi = np.flatnonzero(lower_g == c)
            if not len(gi):
                continue
            m = iou_fn(boxes[di], gt_boxes[gi], num_threads=1)
            r, k = np.nonzero(m >= MIN_IOU - 1e-12)
            pairs.append(np.column_stack([di[r], gi[k], m[r, k]]))
    return np.concatenate(pairs) if pairs else np.zeros((0, 3))


def true_positives(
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


@dataclass
class GroundTruth:
    """The ground truth of a set of scans for :func:`pseudo_label_quality`:
    each object's class `names` and `scan` (index), whether each scan has
    labels (`has_gt`), and the candidate matches `pairs` (detection, object,
    IoU) with indices into the whole set's boxes and objects."""

    names: np.ndarray
    scan: np.ndarray
    has_gt: np.ndarray
    pairs: np.ndarray


def pseudo_label_quality(
    stage_masks: dict,
    classes: list,
    truth: GroundTruth,
    *,
    names: np.ndarray,
    lower: np.ndarray,
    scores: np.ndarray,
    box_scan: np.ndarray,
    box_in: np.ndarray,
    scan_out: np.ndarray,
) -> dict:
    """:attr:`RefineReport.quality`: `quality[stage][overlap][cls]` for the
    boxes of each stage's mask over the concatenated boxes (`names`, their
    lower-cased `lower`, `scores`, their scan `box_scan`), counting only the
    boxes (`box_in`) and labelled scans (`scan_out`) that get pseudo-labels."""
    gt_names, gt_scan, has_gt, pairs = truth.names, truth.scan, truth.has_gt, truth.pairs
    gt_in = scan_out[gt_scan] if len(gt_scan) else np.zeros(0, bool)
    gt_in &= has_gt[gt_scan] if len(gt_scan) else gt_in
    gt_lower = np.char.lower(gt_names) if len(gt_names) else gt_names
    in_scan_pairs = pairs
    if len(pairs):
        in_scan_pairs = pairs[box_in[pairs[:, 0].astype(np.int64)] & has_gt[box_scan[pairs[:, 0].astype(np.int64)]]]
    det_gt = box_in & has_gt[box_scan]
    uniq, inv = np.unique(lower, return_inverse=True)
    thr_boxes = {
        ov: np.array([iou_threshold(c, ov) for c in uniq], np.float64)[inv.reshape(-1)] for ov in ("strict", "loose")
    }
    quality = {}
    for st, m in stage_masks.items():
        quality[st] = {}
        for overlap in ("strict", "loose"):
            thr_box = thr_boxes[overlap]
            tp = true_positives(in_scan_pairs, m & det_gt, scores, thr_box, box_scan)
            row = {}
            for c in classes:
                lc = c.lower()
                n_det = int((m & det_gt & (names == c)).sum())
                n_gt = int((gt_in & (gt_lower == lc)).sum()) if len(gt_lower) else 0
                n_tp = int((tp & (names == c)).sum())
                row[c] = {
                    "tp": n_tp,
                    "det": n_det,
                    "gt": n_gt,
                    "precision": n_tp / n_det if n_det else None,
                    "recall": n_tp / n_gt if n_gt else None,
                }
            quality[st][overlap] = row
    return quality
