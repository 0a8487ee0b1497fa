"""Posterior Filtering (PO-F, docs/method.md §3.2): the top k_c boxes of each
class c by score over the whole set of scans, with the class caps
k_c = beta * N_c^S / N_scenes^S * N_scenes^T.

* :func:`class_caps` -- k_c from a source's statistics (KITTI's by default,
  :data:`KITTI_COUNTS` over :data:`KITTI_SCENES` scans; or
  :func:`source_statistics` of a labelled source dataset).
* :func:`po_masks` / :func:`po_filter` -- PO-F over per-scan detections.

:func:`topk_mask` (over boxes already concatenated) is what
:func:`rote.method.refine.refine` runs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from rote.data.detections import check_detections, num_boxes, select_boxes
from rote.utils.checks import as_choice
from rote.utils.deprecation import renamed_value

__all__ = [
    "KITTI_COUNTS",
    "KITTI_SCENES",
    "CAP_RULES",
    "OLD_CAP_RULES",
    "source_statistics",
    "class_caps",
    "po_masks",
    "po_filter",
]

# KITTI train split (3,712 scans): ground-truth objects per class (the paper's N_c^S).
KITTI_COUNTS = {"Car": 14357, "Pedestrian": 2207, "Cyclist": 734}
KITTI_SCENES = 3712

CAP_RULES = ("top-k", "threshold")
OLD_CAP_RULES = {"reference": "threshold"}  # deprecated names


# --------------------------------------------------------------------------- the caps


def as_nonnegative_number(value, name: str, *, positive: bool = False) -> float:
    """`value` as a non-negative (or, with `positive`, positive) finite float, or a ValueError."""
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
    n_s = as_nonnegative_number(source_scenes, "source_scenes", positive=True)
    n_t = as_nonnegative_number(target_scenes, "target_scenes")
    b = as_nonnegative_number(beta, "beta")
    caps = {}
    for name, count in source_counts.items():
        if not isinstance(name, str) or not name:
            raise ValueError(f"source_counts keys must be class names, got {name!r}")
        c = as_nonnegative_number(count, f"source_counts[{name!r}]")
        caps[name] = int(b * (c / n_s) * n_t)
    return caps


def caps_lookup(caps) -> dict:
    """`caps` checked, keyed by lower-cased class name: {name: k}."""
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


# --------------------------------------------------------------------------- the filter


def topk_mask(scores: np.ndarray, cls: np.ndarray, eligible: np.ndarray, caps_by_cls: dict, rule: str) -> np.ndarray:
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
    rule = renamed_value(rule, OLD_CAP_RULES, "rule")
    as_choice(rule, CAP_RULES, "rule")
    caps_by_cls = caps_lookup(caps)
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
    keep = topk_mask(scores, names, elig, caps_by_cls, rule)
    return np.split(keep, np.cumsum(counts)[:-1])


def po_filter(detections, caps, *, rule: str = "top-k") -> list:
    """PO-F (docs/method.md §3.2): keep the top ``caps[c]`` boxes of each class c by
    score over the whole set of scans (not per scan). Returns new per-scan
    dicts (same scans, same order; every per-box field filtered).

    Class names match `caps` ignoring case; a class missing from `caps`
    keeps no box. `rule`: ``"top-k"`` keeps exactly min(k, n) boxes, ties in
    score broken by scan order, then box order; ``"threshold"`` (old name
    ``"reference"``) is the authors' threshold rule -- keep a box iff its score is strictly above
    the (k+1)-th highest score of its class (so boxes tied at the cap are
    all dropped, and with k >= n the lowest-scoring box goes too).
    """
    dets = check_detections(detections)
    masks = po_masks(dets, caps, rule=rule)
    return [select_boxes(d, m) for d, m in zip(dets, masks)]
