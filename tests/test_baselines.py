"""Baselines: Statistical Normalization, ST3D thresholds and memory bank, vanilla self-training."""

import numpy as np
import pytest

from rote.method.baselines import (
    ST3DMemoryBank,
    mean_box_size,
    st3d_threshold,
    statistical_normalization,
    vanilla_pseudo_labels,
)


def _det(fid, names, scores, boxes):
    return {
        "frame_id": fid,
        "name": np.array(names, dtype="<U10"),
        "score": np.array(scores, float),
        "boxes_lidar": np.array(boxes, float).reshape(-1, 7),
    }


# --------------------------------------------------------------------------- SN


def test_statistical_normalization_hand_worked():
    box = np.array([[10.0, 5.0, 1.0, 4.0, 2.0, 1.5, np.pi / 2]])  # heading +y: length along y
    # Points in the box's own axes (lx along heading, ly left, lz up from the centre).
    local = np.array([[1.0, 0.5, 0.25], [-1.9, -0.9, -0.7], [0.0, 0.0, 0.0]])
    c, s = np.cos(box[0, 6]), np.sin(box[0, 6])
    world = np.column_stack(
        [
            box[0, 0] + c * local[:, 0] - s * local[:, 1],
            box[0, 1] + s * local[:, 0] + c * local[:, 1],
            box[0, 2] + local[:, 2],
        ]
    )
    outside = np.array([[30.0, 30.0, 0.0]])
    pts = np.column_stack([np.vstack([world, outside]), np.arange(4)]).astype(np.float32)  # + intensity
    src, tgt = np.array([4.0, 2.0, 1.5]), np.array([5.0, 2.2, 1.8])
    new_pts, new_boxes = statistical_normalization(pts, box, ["Car"], tgt, src)
    np.testing.assert_allclose(new_boxes[0, 3:6], [5.0, 2.2, 1.8])
    assert new_boxes[0, 2] == pytest.approx(1.0 + 0.15)  # bottom stays at z = 0.25
    scale = tgt / src
    want_local = np.column_stack(
        [local[:, 0] * scale[0], local[:, 1] * scale[1], (local[:, 2] + 0.75) * scale[2] - 0.75]
    )
    want = np.column_stack(
        [
            box[0, 0] + c * want_local[:, 0] - s * want_local[:, 1],
            box[0, 1] + s * want_local[:, 0] + c * want_local[:, 1],
            box[0, 2] + want_local[:, 2],
        ]
    )
    np.testing.assert_allclose(new_pts[:3, :3], want, atol=1e-5)
    np.testing.assert_array_equal(new_pts[3], pts[3])  # outside points unchanged
    np.testing.assert_array_equal(new_pts[:, 3], pts[:, 3])  # intensity kept
    # The scaled points stay inside the scaled box, at the same relative positions.
    rel_old = local[:, :2] / (src[:2] / 2)
    rel_new = want_local[:, :2] / (tgt[:2] / 2)
    np.testing.assert_allclose(rel_old, rel_new)
    # About the centre in z instead.
    p2, b2 = statistical_normalization(pts, box, ["Car"], tgt, src, z_anchor="centre")
    assert b2[0, 2] == 1.0
    np.testing.assert_allclose(p2[:3, 2], box[0, 2] + local[:, 2] * scale[2], atol=1e-5)


def test_sn_other_classes_untouched_and_errors():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 0.8, 0.7, 1.7, 0]], float)
    pts = np.array([[0.5, 0.2, 0.1], [10.1, 0.1, 0.2]], np.float32)
    p, b = statistical_normalization(pts, boxes, ["Car", "Pedestrian"], [4.5, 2, 1.5], [4, 2, 1.5])
    np.testing.assert_array_equal(b[1], boxes[1])
    np.testing.assert_array_equal(p[1], pts[1])
    assert p[0, 0] == pytest.approx(0.5 * 4.5 / 4)
    with pytest.raises(ValueError, match="non-positive"):
        statistical_normalization(pts, boxes, ["Car", "Pedestrian"], [0.1, 2, 1.5], [4.5, 2, 1.5])
    with pytest.raises(ValueError, match="names"):
        statistical_normalization(pts, boxes, ["Car"], [4, 2, 1], [4, 2, 1])
    with pytest.raises(ValueError, match="target_size"):
        statistical_normalization(pts, boxes, ["Car", "Car"], [4, 2], [4, 2, 1])


def test_mean_box_size():
    b1 = np.array([[0, 0, 0, 4, 2, 1, 0], [0, 0, 0, 1, 1, 2, 0]], float)
    b2 = np.array([[0, 0, 0, 6, 2, 2, 0]], float)
    np.testing.assert_allclose(mean_box_size([b1, b2], [["Car", "Pedestrian"], ["Car"]]), [5, 2, 1.5])
    np.testing.assert_allclose(mean_box_size(b1, ["Car", "Pedestrian"], "Pedestrian"), [1, 1, 2])
    with pytest.raises(ValueError, match="no box"):
        mean_box_size(b2, ["Car"], "Cyclist")


# --------------------------------------------------------------------------- thresholds


def test_vanilla_and_st3d_thresholds():
    d = _det("0", ["Car", "Car", "Pedestrian", "Cyclist"], [0.7, 0.3, 0.55, 0.1], np.zeros((4, 7)))
    v = vanilla_pseudo_labels([d])[0]
    assert v["score"].tolist() == [0.7]
    v = vanilla_pseudo_labels([d], score_threshold={"car": 0.2, "Pedestrian": 0.5})[0]
    assert v["name"].tolist() == ["Car", "Car", "Pedestrian"]  # Cyclist: no threshold -> none
    s = st3d_threshold([d])[0]
    assert s["score"].tolist() == [0.7, 0.3, 0.55]  # 0.1 < 0.2 removed
    assert s["ignored"].tolist() == [False, True, True]
    with pytest.raises(ValueError, match="neg_thresh"):
        st3d_threshold([d], pos_thresh=0.2, neg_thresh=0.6)


# --------------------------------------------------------------------------- memory bank


def _box(x, y=0.0):
    return [x, y, 0.0, 4.0, 2.0, 1.5, 0.0]


def test_memory_bank_consistency_ensembling():
    bank = ST3DMemoryBank()
    r0 = bank.update([_det("f", ["Car", "Car", "Pedestrian"], [0.9, 0.7, 0.8], [_box(0), _box(20), _box(40)])])[0]
    assert r0["memory_counter"].tolist() == [0, 0, 0] and not r0["ignored"].any()
    # Round 1: box 0 matched with a lower score (kept), box 20 matched with a higher score (replaced),
    # the pedestrian unmatched (a Car at the same place does not match another class), a new car.
    r1 = bank.update(
        [_det("f", ["Car", "Car", "Car", "Car"], [0.8, 0.95, 0.9, 0.85], [_box(0.5), _box(20.3), _box(40), _box(60)])]
    )[0]
    assert r1["name"].tolist() == ["Car", "Car", "Pedestrian", "Car", "Car"]
    np.testing.assert_allclose(r1["score"], [0.9, 0.95, 0.8, 0.9, 0.85])
    np.testing.assert_allclose(r1["boxes_lidar"][:, 0], [0, 20.3, 40, 40, 60])
    assert r1["memory_counter"].tolist() == [0, 0, 1, 0, 0]
    # Rounds 2 and 3: nothing detected -> counters 1, 2 (ignored), then 3 (removed).
    r2 = bank.update([_det("f", [], [], np.zeros((0, 7)))])[0]
    assert r2["memory_counter"].tolist() == [1, 1, 2, 1, 1]
    assert r2["ignored"].tolist() == [False, False, True, False, False]
    r3 = bank.update([_det("f", [], [], np.zeros((0, 7)))])[0]
    assert r3["memory_counter"].tolist() == [2, 2, 2, 2]
    assert r3["ignored"].all() and r3["name"].tolist() == ["Car"] * 4
    # A match resets the counter and lifts the voting ignore.
    r4 = bank.update([_det("f", ["Car"], [0.99], [_box(0.2)])])[0]
    assert r4["memory_counter"][0] == 0 and not r4["ignored"][0] and r4["score"][0] == 0.99
    assert len(r4["name"]) == 1  # the others reached 3 misses
    assert len(bank.pseudo_labels()) == 1


def test_memory_bank_against_direct():
    """Random rounds vs a direct per-box implementation of the rules."""
    from rote.geometry.boxes import iou_bev

    rng = np.random.default_rng(0)
    bank = ST3DMemoryBank()
    mem = []  # list of [name, score, box, counter, score_ignored]
    for rnd in range(8):
        n = int(rng.integers(0, 8))
        names = rng.choice(["Car", "Pedestrian"], n)
        scores = np.round(rng.random(n), 3)
        boxes = np.array([_box(float(rng.integers(0, 8)) * 6 + rng.normal(0, 0.5), 0) for _ in range(n)]).reshape(-1, 7)
        out = bank.update([_det("s", names, scores, boxes)])[0]
        new = [[str(nm), float(sc), b, 0, sc < 0.6] for nm, sc, b in zip(names, scores, boxes) if sc >= 0.2]
        if not mem:
            mem = new
        elif not new:
            for m in mem:
                m[3] += 1
            mem = [m for m in mem if m[3] < 3]
        else:
            iou = iou_bev(np.array([m[2] for m in mem]), np.array([x[2] for x in new]))
            same = np.array([[m[0] == x[0] for x in new] for m in mem])
            iou = np.where(same, iou, 0)
            for i, m in enumerate(mem):
                j = int(np.argmax(iou[i]))
                if iou[i, j] >= 0.1:
                    if new[j][1] > m[1]:
                        m[:3] = new[j][:3]
                        m[4] = new[j][4]
                    m[3] = 0
                else:
                    m[3] += 1
            appear = [x for j, x in enumerate(new) if iou[:, j].max() < 0.1]
            mem = [m for m in mem if m[3] < 3] + appear
        assert out["name"].tolist() == [m[0] for m in mem]
        np.testing.assert_allclose(out["score"], [m[1] for m in mem])
        assert out["memory_counter"].tolist() == [m[3] for m in mem]
        assert out["ignored"].tolist() == [bool(m[4] or m[3] >= 2) for m in mem]


def test_memory_bank_bad_settings():
    for kw in (dict(match_iou=2), dict(ignore_after=0), dict(ignore_after=3, remove_after=2), dict(iou="x")):
        with pytest.raises(ValueError):
            ST3DMemoryBank(**kw)
