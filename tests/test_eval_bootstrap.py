"""rote.eval.bootstrap: the paired block bootstrap of AP differences."""

import numpy as np
import pytest

from rote.eval.bootstrap import paired_bootstrap, scan_blocks
from rote.eval.kitti import evaluate_by_range

CLASSES = ("Car", "Pedestrian")


def anno(fid, rows, score=None):
    """rows: (name, x, z) boxes in the camera frame, KITTI-sized."""
    dims = {"Car": [3.9, 1.56, 1.6], "Pedestrian": [0.8, 1.75, 0.6]}
    a = {
        "frame_id": fid,
        "name": np.array([r[0] for r in rows], dtype="<U16"),
        "truncated": np.zeros(len(rows)),
        "occluded": np.zeros(len(rows)),
        "alpha": np.zeros(len(rows)),
        "bbox": np.zeros((len(rows), 4)),
        "dimensions": np.array([dims[r[0]] for r in rows]).reshape(-1, 3),
        "location": np.array([[r[1], 1.7, r[2]] for r in rows]).reshape(-1, 3),
        "rotation_y": np.zeros(len(rows)),
    }
    if score is not None:
        a["score"] = np.asarray(score, float)
    return a


def world(seed=0, scans=12):
    """Ground truth and two detectors: `good` finds every object, `noisy`
    misses some and adds false positives."""
    rng = np.random.default_rng(seed)
    gt, good, noisy = [], [], []
    for k in range(scans):
        rows = [("Car", rng.uniform(-10, 10), rng.uniform(5, 70)) for _ in range(rng.integers(0, 4))]
        rows += [("Pedestrian", rng.uniform(-10, 10), rng.uniform(5, 40)) for _ in range(rng.integers(0, 3))]
        fid = f"{k:06d}"
        gt.append(anno(fid, rows))
        good.append(anno(fid, rows, rng.uniform(0.5, 1, len(rows))))
        kept = [r for r in rows if rng.random() < 0.6]
        fps = [("Car", rng.uniform(-10, 10), rng.uniform(5, 70)) for _ in range(rng.integers(0, 2))]
        noisy.append(anno(fid, kept + fps, rng.uniform(0, 1, len(kept) + len(fps))))
    return gt, good, noisy


def test_scan_blocks_split_each_traversal_into_runs():
    ids = ["a0", "a1", "a2", "b0", "a3", "b1"]
    trav = {"a0": "A", "a1": "A", "a2": "A", "a3": "A", "b0": "B", "b1": "B"}
    assert scan_blocks(ids, trav, 2) == [[0, 1], [2, 4], [3, 5]]
    assert scan_blocks(ids, trav, 10) == [[0, 1, 2, 4], [3, 5]]
    with pytest.raises(ValueError, match="in no traversal"):
        scan_blocks(["zz"], trav, 2)
    with pytest.raises(ValueError, match="block"):
        scan_blocks(ids, trav, 0)


def test_point_estimates_are_the_plain_ap():
    gt, good, noisy = world()
    res = paired_bootstrap(gt, noisy, good, CLASSES, [[i] for i in range(len(gt))], n=50)
    ref_a = evaluate_by_range(gt, noisy, CLASSES, ranges=((0, 80),))
    ref_b = evaluate_by_range(gt, good, CLASSES, ranges=((0, 80),))
    for c in CLASSES:
        assert res[c]["a"] == pytest.approx(ref_a.ap("bev", c, (0, 80)))
        assert res[c]["b"] == pytest.approx(ref_b.ap("bev", c, (0, 80)))
        assert res[c]["diff"] == pytest.approx(res[c]["a"] - res[c]["b"])
        # The perfect detector is at least as good on every resample.
        assert res[c]["high"] <= 1e-9 and res[c]["p_a_better"] == 0.0
        assert res[c]["low"] <= res[c]["diff"] <= res[c]["high"] + 1e-9


def test_identical_detectors_differ_by_nothing():
    gt, _, noisy = world(1)
    res = paired_bootstrap(gt, noisy, noisy, CLASSES, [[i] for i in range(len(gt))], n=30)
    for c in CLASSES:
        assert res[c]["diff"] == res[c]["low"] == res[c]["high"] == 0.0 and res[c]["p_a_better"] == 0.0


def test_one_block_of_everything_resamples_the_whole_split():
    gt, good, noisy = world(2)
    res = paired_bootstrap(gt, good, noisy, CLASSES, [list(range(len(gt)))], n=20)
    for c in CLASSES:
        assert res[c]["low"] == pytest.approx(res[c]["diff"]) and res[c]["high"] == pytest.approx(res[c]["diff"])


def test_seeded_and_paired_by_frame_id():
    gt, good, noisy = world(3)
    blocks = [[i] for i in range(len(gt))]
    a = paired_bootstrap(gt, noisy, good, CLASSES, blocks, n=40, seed=5)
    # Detections in another scan order are paired by frame_id: the same result.
    b = paired_bootstrap(gt, noisy[::-1], good[::-1], CLASSES, blocks, n=40, seed=5)
    assert a == b


def test_bad_input():
    gt, good, noisy = world(4)
    blocks = [[i] for i in range(len(gt))]
    with pytest.raises(ValueError, match="covers 11 of the 12"):
        paired_bootstrap(gt, noisy[1:], good, CLASSES, blocks)
    with pytest.raises(ValueError, match="no ground truth"):
        paired_bootstrap(gt[1:], noisy, good, CLASSES, blocks[:-1])
    with pytest.raises(ValueError, match="outside"):
        paired_bootstrap(gt, noisy, good, CLASSES, [[0, 12]])
    with pytest.raises(ValueError, match="non-empty"):
        paired_bootstrap(gt, noisy, good, CLASSES, [[]])
    with pytest.raises(ValueError, match="resamples"):
        paired_bootstrap(gt, noisy, good, CLASSES, blocks, n=0)
    with pytest.raises(ValueError, match="level"):
        paired_bootstrap(gt, noisy, good, CLASSES, blocks, level=1.0)
