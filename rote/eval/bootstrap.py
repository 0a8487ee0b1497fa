"""How large an AP difference one val split can resolve: a paired block
bootstrap over scans.

Consecutive scans of a drive see the same objects (a parked car stays in
view for a dozen scans), so scans are resampled in blocks of consecutive
scans of one traversal, and both detectors are scored on the same resample
(paired), so what the val split has in common cancels out of the
difference. The interval is the percentile interval of the resampled
differences; ``p_a_better`` the share of resamples in which `a` scores
higher.
"""

from __future__ import annotations

import numpy as np

from rote.eval.annotations import align
from rote.eval.kitti import evaluate_by_range


def scan_blocks(frame_ids, traversal_of, block: int) -> list[list[int]]:
    """Indices into `frame_ids`, grouped into runs of at most `block`
    consecutive scans of one traversal (scans in the order given).
    `traversal_of` maps a frame id to its traversal's name."""
    if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
        raise ValueError(f"block must be a positive number of scans, got {block!r}")
    by_trav: dict = {}
    for i, f in enumerate(frame_ids):
        if f not in traversal_of:
            raise ValueError(f"scan {f!r} is in no traversal")
        by_trav.setdefault(traversal_of[f], []).append(i)
    return [idx[k : k + block] for idx in by_trav.values() for k in range(0, len(idx), block)]


def _ap_by_class(gt, dt, classes, metric, overlap, depth, recall_points):
    r = evaluate_by_range(gt, dt, classes, ranges=(depth,), metrics=(metric,))
    return np.array([r.ap(metric, c, depth, recall_points=recall_points, overlap=overlap) for c in classes])


def paired_bootstrap(
    gt_annos,
    dt_a,
    dt_b,
    classes,
    blocks,
    *,
    n: int = 1000,
    level: float = 0.9,
    metric: str = "bev",
    overlap: str = "strict",
    depth=(0, 80),
    recall_points: int = 40,
    seed: int = 0,
) -> dict:
    """AP of detections `dt_a` and `dt_b` (per-scan dicts, the same scans as
    `gt_annos`, paired by ``frame_id``) and the bootstrap distribution of
    their difference. `blocks`: lists of indices into the scans of
    `gt_annos` (:func:`scan_blocks`); each resample draws as many blocks,
    with replacement. Returns ``{class: {"a", "b", "diff", "low", "high",
    "p_a_better"}}`` with AP in percent and (low, high) the `level`
    percentile interval of the difference."""
    classes = list(classes)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive number of resamples, got {n!r}")
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    gt = list(gt_annos)
    pairs = []
    for name, dt in (("dt_a", dt_a), ("dt_b", dt_b)):
        _, d = align(gt, dt, dt_name=name)
        if len(d) != len(gt):
            raise ValueError(f"{name} covers {len(d)} of the {len(gt)} ground-truth scans")
        pos = {x["frame_id"]: x for x in d}
        pairs.append([pos[x["frame_id"]] for x in gt])
    blocks = [list(map(int, b)) for b in blocks]
    if not blocks or any(not b for b in blocks):
        raise ValueError("blocks must be non-empty lists of scan indices")
    flat = [i for b in blocks for i in b]
    if min(flat) < 0 or max(flat) >= len(gt):
        raise ValueError(f"blocks index scans outside 0..{len(gt) - 1}")

    def score(idx):
        g = [gt[i] for i in idx]
        # A scan drawn twice is two scans to the evaluation: give it distinct ids.
        g = [{**x, "frame_id": f"{k}"} for k, x in enumerate(g)]
        a = [{**pairs[0][i], "frame_id": f"{k}"} for k, i in enumerate(idx)]
        b = [{**pairs[1][i], "frame_id": f"{k}"} for k, i in enumerate(idx)]
        return (
            _ap_by_class(g, a, classes, metric, overlap, depth, recall_points),
            _ap_by_class(g, b, classes, metric, overlap, depth, recall_points),
        )

    a0, b0 = score(list(range(len(gt))))
    rng = np.random.default_rng(seed)
    diffs = np.empty((n, len(classes)))
    for k in range(n):
        draw = rng.integers(0, len(blocks), len(blocks))
        a, b = score([i for j in draw for i in blocks[j]])
        diffs[k] = a - b
    q = (1 - level) / 2
    lo, hi = np.quantile(diffs, [q, 1 - q], axis=0)
    return {
        c: {
            "a": float(a0[j]),
            "b": float(b0[j]),
            "diff": float(a0[j] - b0[j]),
            "low": float(lo[j]),
            "high": float(hi[j]),
            "p_a_better": float((diffs[:, j] > 0).mean()),
        }
        for j, c in enumerate(classes)
    }
