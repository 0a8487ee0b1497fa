"""The baselines the paper compares Rote-DA with (docs/method.md §5).

* Statistical Normalization (SN, Wang et al. 2020): the source's car boxes,
  and the points inside them, are scaled to the target domain's mean car
  size -- :func:`statistical_normalization`, with :func:`mean_box_size`.
* ST3D's pseudo-label machinery (Yang et al. 2021): score thresholds and the
  memory bank with consistency ensembling -- :func:`st3d_threshold` and
  :class:`ST3DMemoryBank`.
* Vanilla self-training: detections above a score threshold, no filtering --
  :func:`vanilla_pseudo_labels`.

Detections and pseudo-labels are per-scan dicts in the OpenPCDet layout
(see :mod:`rote.data.detections`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from rote.data.detections import check_detections, frame_key, num_boxes, select_boxes
from rote.geometry.boxes import as_lidar_boxes, iou_3d, iou_bev, points_in_boxes
from rote.utils.checks import as_finite

__all__ = ["mean_box_size", "statistical_normalization", "st3d_threshold", "ST3DMemoryBank", "vanilla_pseudo_labels"]


# --------------------------------------------------------------------------- Statistical Normalization


def mean_box_size(boxes, names, cls: str = "Car") -> np.ndarray:
    """Mean (dx, dy, dz) of the boxes of class `cls` (a list of per-scan box
    arrays and name arrays, or one of each). ValueError if there is none."""
    if isinstance(boxes, np.ndarray) or (len(boxes) and np.ndim(boxes[0]) == 1):
        boxes, names = [boxes], [names]
    sizes = []
    for b, n in zip(boxes, names):
        b = as_lidar_boxes(b)
        n = np.asarray(n).astype(str)
        if len(n) != len(b):
            raise ValueError(f"{len(b)} boxes but {len(n)} names")
        sizes.append(b[n == cls, 3:6])
    s = np.concatenate(sizes) if sizes else np.zeros((0, 3))
    if not len(s):
        raise ValueError(f"no box of class {cls!r} to average")
    return s.mean(axis=0)


def _as_size(size, name) -> np.ndarray:
    s = np.asarray(size, np.float64)
    if s.shape != (3,) or not np.isfinite(s).all() or (s <= 0).any():
        raise ValueError(f"{name} must be three positive sizes (dx, dy, dz), got {size!r}")
    return s


def statistical_normalization(
    points, boxes, names, target_size, source_size, *, classes=("Car",), z_anchor: str = "bottom"
):
    """SN for one source scan: returns ``(points, boxes)``, new arrays.

    Each box of `classes` changes size by ``target_size - source_size`` (the
    domains' mean (dx, dy, dz), e.g. from :func:`mean_box_size`), as in Wang
    et al.; the points inside it (the first such box, in box order) are
    scaled with it in the box's own axes -- about the box centre in x and y
    and, with ``z_anchor="bottom"`` (default), about the bottom face in z, so
    the car stays on the ground (``"centre"``: about the centre in z too).
    Extra point columns (intensity) are kept. A box that would get a
    non-positive size raises ValueError.
    """
    from rote.utils.checks import as_points

    pts = as_points(points).copy()
    b = as_lidar_boxes(boxes).copy()
    n = np.asarray(names).astype(str)
    if len(n) != len(b):
        raise ValueError(f"{len(b)} boxes but {len(n)} names")
    if z_anchor not in ("bottom", "centre"):
        raise ValueError(f"z_anchor must be 'bottom' or 'centre', got {z_anchor!r}")
    delta = _as_size(target_size, "target_size") - _as_size(source_size, "source_size")
    sel = np.flatnonzero(np.isin(n, list(classes)))
    if not len(sel):
        return pts, b
    new_size = b[sel, 3:6] + delta
    if (new_size <= 0).any():
        raise ValueError(f"box {int(sel[np.flatnonzero((new_size <= 0).any(1))[0]])} would get a non-positive size")
    owner = points_in_boxes(pts, b[sel])
    inside = np.flatnonzero(owner >= 0)
    k = sel[owner[inside]]
    scale = new_size / b[sel, 3:6]
    s = scale[owner[inside]]
    c, sn = np.cos(b[k, 6]), np.sin(b[k, 6])
    d = pts[inside, :3].astype(np.float64) - b[k, :3]
    lx = c * d[:, 0] + sn * d[:, 1]
    ly = -sn * d[:, 0] + c * d[:, 1]
    lz = d[:, 2]
    if z_anchor == "bottom":
        half = b[k, 5] / 2
        lz = (lz + half) * s[:, 2] - half  # distance from the bottom scales; relative to the old centre
    else:
        lz = lz * s[:, 2]
    lx, ly = lx * s[:, 0], ly * s[:, 1]
    pts[inside, 0] = (b[k, 0] + c * lx - sn * ly).astype(np.float32)
    pts[inside, 1] = (b[k, 1] + sn * lx + c * ly).astype(np.float32)
    pts[inside, 2] = (b[k, 2] + lz).astype(np.float32)
    b[sel, 3:6] = new_size
    if z_anchor == "bottom":
        b[sel, 2] += delta[2] / 2
    return pts, b


# --------------------------------------------------------------------------- thresholds


def _thresholds(value, name) -> dict | float:
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            out[str(k).lower()] = _score(v, f"{name}[{k!r}]")
        return out
    return _score(value, name)


def _score(v, name) -> float:
    return as_finite(v, name)


def _per_box(thr, names: np.ndarray, default: float | None, name: str) -> np.ndarray:
    if not isinstance(thr, dict):
        return np.full(len(names), thr)
    out = np.empty(len(names))
    for i, n in enumerate(np.char.lower(names.astype(str)) if len(names) else []):
        if n in thr:
            out[i] = thr[n]
        elif default is not None:
            out[i] = default
        else:
            raise ValueError(f"{name} has no threshold for class {names[i]!r}")
    return out


def vanilla_pseudo_labels(detections, score_threshold=0.6) -> list:
    """Vanilla self-training: keep the detections with score >=
    `score_threshold` (a number, or class -> number; classes matched
    ignoring case, a class without a threshold keeps no box), no other
    filtering. Returns new per-scan dicts."""
    dets = check_detections(detections)
    thr = _thresholds(score_threshold, "score_threshold")
    out = []
    for d in dets:
        t = _per_box(thr, d["name"], math.inf, "score_threshold")
        out.append(select_boxes(d, np.asarray(d["score"], np.float64) >= t))
    return out


def st3d_threshold(detections, *, pos_thresh=0.6, neg_thresh=0.2) -> list:
    """ST3D's score thresholds: boxes scoring below `neg_thresh` are removed,
    those in [neg_thresh, pos_thresh) are kept as *ignored* (their region is
    neither positive nor negative in training), the rest are positives.
    Each returned dict gets ``ignored`` (bool per box). Thresholds: numbers
    or class -> number."""
    dets = check_detections(detections)
    pos = _thresholds(pos_thresh, "pos_thresh")
    neg = _thresholds(neg_thresh, "neg_thresh")
    out = []
    for d in dets:
        s = np.asarray(d["score"], np.float64)
        p = _per_box(pos, d["name"], None, "pos_thresh")
        n = _per_box(neg, d["name"], None, "neg_thresh")
        if (n > p).any():
            raise ValueError("neg_thresh must not exceed pos_thresh")
        kept = select_boxes(d, s >= n)
        kept["ignored"] = s[s >= n] < p[s >= n]
        out.append(kept)
    return out


# --------------------------------------------------------------------------- the memory bank


class ST3DMemoryBank:
    """ST3D's pseudo-label memory with consistency ensembling and memory voting.

    For every scan it remembers boxes (name, score, box, an unmatched
    counter, an ignored flag). :meth:`update` merges a round's thresholded
    detections (:func:`st3d_threshold` is applied first) into the memory:

    * each memorised box is matched with the new box of the same class with
      the highest IoU (``iou``: "bev" by default, or "3d"); a match needs IoU
      >= `match_iou` (0.1). Matched: the box with the higher score is kept
      (ties keep the memorised one) and the counter is reset to 0.
    * unmatched memorised boxes count one more miss; at `ignore_after` (2)
      misses a box becomes ignored, at `remove_after` (3) it is removed.
    * new boxes that match no memorised box are added (counter 0).

    A box's ``ignored`` flag is set if its score is in ST3D's ignore band or
    its miss counter reached `ignore_after`. :meth:`pseudo_labels` gives the
    memory as per-scan dicts with ``ignored`` and ``memory_counter``.
    """

    def __init__(self, *, pos_thresh=0.6, neg_thresh=0.2, match_iou=0.1, ignore_after=2, remove_after=3, iou="bev"):
        self.pos_thresh = _thresholds(pos_thresh, "pos_thresh")
        self.neg_thresh = _thresholds(neg_thresh, "neg_thresh")
        self.match_iou = _score(match_iou, "match_iou")
        if not 0 <= self.match_iou <= 1:
            raise ValueError(f"match_iou must be in [0, 1], got {match_iou!r}")
        for name, v in (("ignore_after", ignore_after), ("remove_after", remove_after)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if remove_after < ignore_after:
            raise ValueError("remove_after must be >= ignore_after")
        if iou not in ("bev", "3d"):
            raise ValueError(f"iou must be 'bev' or '3d', got {iou!r}")
        self.ignore_after, self.remove_after, self.iou = int(ignore_after), int(remove_after), iou
        self.memory: dict = {}

    def _entry(self, det) -> dict:
        return {
            "det": det,
            "counter": np.zeros(num_boxes(det), np.int64),
            "score_ignored": np.asarray(det["ignored"], bool),
        }

    def update(self, detections) -> list:
        """Merge one round of detections (raw detector output for some scans)
        into the memory; returns the pseudo-labels of those scans."""
        new = st3d_threshold(detections, pos_thresh=self.pos_thresh, neg_thresh=self.neg_thresh)
        keys = []
        for d in new:
            key = frame_key(d["frame_id"])
            keys.append(key)
            old = self.memory.get(key)
            self.memory[key] = self._entry(d) if old is None else self._merge(old, d)
        return [self._output(self.memory[k]) for k in keys]

    def _merge(self, old: dict, new_det: dict) -> dict:
        a, b = old["det"], new_det
        na, nb = num_boxes(a), num_boxes(b)
        if nb == 0 or na == 0:
            if na == 0:
                return self._entry(b)
            counter = old["counter"] + 1
            return self._vote(a, counter, old["score_ignored"])
        ba = np.asarray(a["boxes_lidar"], np.float64)
        bb = np.asarray(b["boxes_lidar"], np.float64)
        m = (iou_bev if self.iou == "bev" else iou_3d)(ba, bb)
        same = np.char.lower(a["name"].astype(str))[:, None] == np.char.lower(b["name"].astype(str))[None, :]
        m = np.where(same, m, 0.0)
        best = m.argmax(axis=1)
        best_iou = m[np.arange(na), best]
        matched = best_iou >= self.match_iou
        sa = np.asarray(a["score"], np.float64)
        sb = np.asarray(b["score"], np.float64)
        take_new = matched & (sb[best] > sa)
        # Merged memory: the memorised boxes, those replaced by better new ones.
        merged = _replace_rows(a, b, np.flatnonzero(take_new), best[take_new])
        score_ignored = old["score_ignored"].copy()
        score_ignored[take_new] = np.asarray(b["ignored"], bool)[best[take_new]]
        counter = old["counter"].copy()
        counter[matched] = 0
        counter[~matched] += 1
        appear = m.max(axis=0) < self.match_iou
        voted = self._vote(merged, counter, score_ignored)
        add = select_boxes(b, appear)
        det = _concat(voted["det"], add)
        return {
            "det": det,
            "counter": np.concatenate([voted["counter"], np.zeros(int(appear.sum()), np.int64)]),
            "score_ignored": np.concatenate([voted["score_ignored"], np.asarray(add["ignored"], bool)]),
        }

    def _vote(self, det, counter, score_ignored) -> dict:
        keep = counter < self.remove_after
        return {"det": select_boxes(det, keep), "counter": counter[keep], "score_ignored": score_ignored[keep]}

    def _output(self, entry) -> dict:
        d = dict(entry["det"])
        d["memory_counter"] = entry["counter"].copy()
        d["ignored"] = entry["score_ignored"] | (entry["counter"] >= self.ignore_after)
        return d

    def pseudo_labels(self) -> list:
        """The whole memory: one dict per remembered scan."""
        return [self._output(e) for e in self.memory.values()]


def _replace_rows(a: dict, b: dict, rows_a: np.ndarray, rows_b: np.ndarray) -> dict:
    out = dict(a)
    if not len(rows_a):
        return out
    from rote.data.detections import per_box_keys

    keys_b = set(per_box_keys(b))
    for key in per_box_keys(a):
        if key not in keys_b:
            continue
        va = np.array(a[key], copy=True)
        vb = np.asarray(b[key])
        if va.dtype.kind in "US" and vb.dtype.kind in "US":
            va = va.astype(f"<U{max(va.dtype.itemsize, vb.dtype.itemsize) // 4}")
        va[rows_a] = vb[rows_b]
        out[key] = va
    return out


def _concat(a: dict, b: dict) -> dict:
    if num_boxes(b) == 0:
        return a
    if num_boxes(a) == 0:
        out = dict(b)
        out["frame_id"] = a["frame_id"]
        return out
    from rote.data.detections import per_box_keys

    out = dict(a)
    keys_b = set(per_box_keys(b))
    for key in per_box_keys(a):
        if key in keys_b:
            out[key] = np.concatenate([np.asarray(a[key]), np.asarray(b[key])])
        else:  # a field only the memory has cannot be extended: leave it out
            del out[key]
    return out
