"""Property-based tests (hypothesis) of the evaluators against the slow
references of tests/_references.py: KITTI AP (rote.eval.kitti, overlaps and
matching in C++) and distance-matched AP (rote.eval.distance).

Scenes are small (a few scans, a few boxes) so that the Python-loop
references stay fast, and are drawn with ties on purpose: scores from a
small set, boxes at exactly 30 / 50 / 80 m, 2D boxes exactly 25 or 40 px
high, detections that copy their ground truth, two ground truths in one
place, DontCare regions, and (distance AP) centres on a half-metre lattice,
so that distances equal the thresholds and two ground truths are equally
near.

Profiles: tests/conftest.py ("short" in CI, ROTE_HYPOTHESIS=long for 100x).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
pytest.importorskip("shapely")
from _references import Reference, ref_ap, to_anno  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from rote.eval import distance, kitti  # noqa: E402


def examples(share: float):
    """`share` of the profile's max_examples (100 short, 10,000 long)."""
    return settings(max_examples=max(1, round(settings.default.max_examples * share)))


# ------------------------------------------------------------------ KITTI

SIZES = {
    "Car": (4.0, 1.6, 1.8),
    "Van": (5.0, 2.2, 2.0),
    "Pedestrian": (0.8, 1.8, 0.6),
    "Person_sitting": (0.8, 1.2, 0.6),
    "Cyclist": (1.8, 1.7, 0.6),
}
GT_NAMES = ["Car", "Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "DontCare"]
STRICT = {"car": 0.7, "pedestrian": 0.5, "cyclist": 0.5}
LOOSE_3D = {"car": 0.5, "pedestrian": 0.25, "cyclist": 0.25}
kitti_scores = st.sampled_from([0.5, 0.9, 0.3]) | st.floats(0.05, 1.0).map(lambda s: round(s, 2))


@st.composite
def kitti_object(draw):
    name = draw(st.sampled_from(GT_NAMES))
    x1, y1 = draw(st.floats(0, 1100)), draw(st.floats(100, 250))
    if name == "DontCare":
        return dict(
            name=name,
            trunc=-1.0,
            occ=-1.0,
            alpha=-10.0,
            bbox=[x1, y1, x1 + draw(st.floats(10, 120)), y1 + draw(st.floats(10, 80))],
            dims=[-1.0, -1.0, -1.0],
            loc=[-1000.0, -1000.0, -1000.0],
            ry=-10.0,
        )
    scale = draw(st.sampled_from([1.0]) | st.floats(0.85, 1.15))
    l, h, w = (v * scale for v in SIZES[name])
    z = draw(st.sampled_from([30.0, 50.0, 80.0]) | st.floats(2.0, 85.0))
    bh = draw(st.sampled_from([25.0, 40.0]) | st.floats(8.0, 150.0))
    return dict(
        name=name,
        trunc=draw(st.sampled_from([0.0, 0.15, 0.3, 0.5, 0.7])),
        occ=float(draw(st.integers(0, 3))),
        alpha=draw(st.floats(-math.pi, math.pi)),
        bbox=[x1, y1, x1 + bh * draw(st.floats(0.5, 2.0)), y1 + bh],
        dims=[l, h, w],
        loc=[draw(st.floats(-0.6, 0.6)) * z, draw(st.floats(1.2, 2.0)), z],
        ry=draw(st.sampled_from([0.0, math.pi / 2]) | st.floats(-math.pi, math.pi)),
    )


@st.composite
def kitti_detection(draw, gt):
    jitter = draw(st.sampled_from([0.0]) | st.floats(0.0, 0.4))  # 0: the ground truth itself
    name = gt["name"] if draw(st.integers(0, 5)) else draw(st.sampled_from(["Car", "Pedestrian", "Cyclist"]))
    loc = [v + jitter * draw(st.floats(-1, 1)) for v in gt["loc"]]
    bbox = [v + 10 * jitter * draw(st.floats(-1, 1)) for v in gt["bbox"]]
    return dict(
        name=name,
        alpha=gt["alpha"] + jitter * draw(st.floats(-1, 1)),
        bbox=bbox,
        dims=[v * (1 + jitter * draw(st.floats(-0.2, 0.2))) for v in gt["dims"]],
        loc=loc,
        ry=gt["ry"] + jitter * draw(st.floats(-1, 1)),
        score=draw(kitti_scores),
    )


@st.composite
def kitti_scenes(draw, max_scans=4, max_objects=5):
    gts, dts = [], []
    for _ in range(draw(st.integers(1, max_scans))):
        rows = draw(st.lists(kitti_object(), max_size=max_objects))
        if rows and rows[0]["name"] != "DontCare" and draw(st.booleans()):
            rows.append(dict(rows[0]))  # two ground truths in one place
        det = []
        for r in rows:
            if r["name"] != "DontCare" and draw(st.integers(0, 4)):
                det.append(draw(kitti_detection(r)))
                if draw(st.integers(0, 5)) == 0:
                    det.append(dict(det[-1], score=draw(kitti_scores)))  # a duplicate detection
        for fp in draw(st.lists(kitti_object(), max_size=2)):  # false positives
            if fp["name"] != "DontCare":
                det.append(
                    dict(fp, name=draw(st.sampled_from(["Car", "Pedestrian", "Cyclist"])), score=draw(kitti_scores))
                )
        gts.append(to_anno(rows, False))
        dts.append(to_anno(det, True))
    return gts, dts


def _min_overlap(metric, cls, overlap):
    return STRICT[cls] if overlap == "strict" or metric in ("bbox", "aos") else LOOSE_3D[cls]


def _no_overlap_near(ref, thresholds):
    """No overlap within rounding (1e-9) of a minimum overlap: there the
    result depends on the last bits of the overlap (C++ in double, the
    reference through shapely), which the metric does not fix."""
    for mats in ref.ov.values():
        for m in mats:
            for t in thresholds:
                if m.size and (np.abs(m - t) < 1e-9).any():
                    return False
    return True


@examples(0.4)
@given(kitti_scenes(), st.sampled_from(["car", "pedestrian", "cyclist"]), st.sampled_from(["easy", "moderate", "hard"]))
def test_kitti_difficulty_ap_matches_reference(scenes, cls, level):
    gts, dts = scenes
    ref = Reference(gts, dts)
    hypothesis.assume(_no_overlap_near(ref, {STRICT[cls], LOOSE_3D[cls]}))
    res = kitti.evaluate(gts, dts, classes=(cls,), num_threads=1)
    statuses = [ref.difficulty_status(g, d, cls, level) for g, d in zip(gts, dts)]
    for metric in ("bbox", "bev", "3d", "aos"):
        for overlap in ("strict", "loose"):
            want = ref.ap(metric, cls, statuses, _min_overlap(metric, cls, overlap))
            for rp in (11, 40):
                got = res.ap(metric, cls, level, recall_points=rp, overlap=overlap)
                assert got == pytest.approx(want[rp], abs=1e-9), (metric, overlap, rp)


@examples(0.2)
@given(kitti_scenes(), st.sampled_from(["car", "pedestrian", "cyclist"]), st.sampled_from(["remove", "ignore"]))
def test_kitti_range_ap_matches_reference(scenes, cls, convention):
    gts, dts = scenes
    ref = Reference(gts, dts)
    hypothesis.assume(_no_overlap_near(ref, {STRICT[cls], LOOSE_3D[cls]}))
    ranges = ((0, 30), (30, 50), (50, 80))
    res = kitti.evaluate_by_range(gts, dts, classes=(cls,), ranges=ranges, convention=convention, num_threads=1)
    for lo, hi in ranges:
        statuses = [ref.range_status(g, d, cls, lo, hi, convention) for g, d in zip(gts, dts)]
        for metric in ("bev", "3d"):
            for overlap in ("strict", "loose"):
                want = ref.ap(metric, cls, statuses, _min_overlap(metric, cls, overlap))
                for rp in (11, 40):
                    got = res.ap(metric, cls, (lo, hi), recall_points=rp, overlap=overlap)
                    assert got == pytest.approx(want[rp], abs=1e-9), (lo, hi, metric, overlap, rp)


@examples(0.1)
@given(
    kitti_scenes(max_scans=2),
    st.sampled_from(["location", "dimensions", "rotation_y", "bbox", "score"]),
    st.sampled_from([np.nan, np.inf, -np.inf]),
    st.data(),
)
def test_kitti_refuses_non_finite_values(scenes, field, bad, data):
    gts, dts = scenes
    k = [i for i, d in enumerate(dts) if len(d["name"])]
    hypothesis.assume(k)
    s = data.draw(st.sampled_from(k))
    broken = [dict(d) for d in dts]
    arr = np.array(broken[s][field], dtype=float)
    arr.reshape(len(arr), -1)[data.draw(st.integers(0, len(arr) - 1)), 0] = bad
    broken[s][field] = arr
    with pytest.raises(ValueError, match="non-finite"):
        kitti.evaluate(gts, broken)


# ------------------------------------------------------------------ distance AP

DIST_CLASSES = ["Car", "Pedestrian", "Cyclist"]
half_metres = st.integers(-140, 140).map(lambda k: k / 2)  # the lattice: distances tie with thresholds
# Points at exactly 30 and 50 m from the sensor (range boundaries): (18, 24), (30, 40), ...
ON_BOUNDARIES = [(30.0, 0.0), (18.0, 24.0), (0.0, -50.0), (30.0, 40.0), (-48.0, 14.0)]


@st.composite
def distance_scenes(draw, max_scans=4, max_boxes=6):
    gt, dt = [], []
    for _ in range(draw(st.integers(1, max_scans))):
        n = draw(st.integers(0, max_boxes))
        names = [draw(st.sampled_from(DIST_CLASSES + ["Truck"])) for _ in range(n)]
        xy = [
            draw(
                st.sampled_from(ON_BOUNDARIES)
                | st.tuples(half_metres, half_metres)
                | st.tuples(st.floats(-70, 70), st.floats(-70, 70))
            )
            for _ in range(n)
        ]
        boxes = np.array([[x, y, 0.0, 4.0, 2.0, 1.5, 0.0] for x, y in xy]).reshape(-1, 7)
        gt.append({"name": np.array(names, dtype="<U16"), "boxes_lidar": boxes})
        dnames, dboxes, scores = [], [], []
        for i in range(n):
            if draw(st.integers(0, 4)):
                step = draw(
                    st.sampled_from([(0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (0.0, 2.0), (4.0, 0.0), (1.5, 2.0)])
                    | st.tuples(st.floats(-3, 3), st.floats(-3, 3))
                )
                dnames.append(names[i] if draw(st.integers(0, 5)) else draw(st.sampled_from(DIST_CLASSES)))
                dboxes.append([xy[i][0] + step[0], xy[i][1] + step[1], 0.0, 4.0, 2.0, 1.5, 0.0])
                scores.append(draw(st.sampled_from([0.5, 0.8, 0.1]) | st.floats(0, 1)))
        for _ in range(draw(st.integers(0, 2))):  # false positives
            x, y = draw(st.tuples(half_metres, half_metres))
            dnames.append(draw(st.sampled_from(DIST_CLASSES)))
            dboxes.append([x, y, 0.0, 1.0, 1.0, 1.0, 0.0])
            scores.append(draw(st.sampled_from([0.5, 0.8]) | st.floats(0, 1)))
        dt.append(
            {
                "name": np.array(dnames, dtype="<U16"),
                "boxes_lidar": np.array(dboxes).reshape(-1, 7),
                "score": np.array(scores, dtype=float),
            }
        )
    return gt, dt


@examples(0.5)
@given(distance_scenes(), st.sampled_from(DIST_CLASSES))
def test_distance_ap_matches_reference(scenes, cls):
    gt, dt = scenes
    ranges = ((0, 30), (30, 50), (50, 80), (0, 80))
    thresholds = (0.5, 1, 2, 4)
    res = distance.evaluate(gt, dt, [cls], thresholds=thresholds, ranges=ranges, num_threads=1)
    for th in thresholds:
        for lo, hi in ranges:
            want = ref_ap(gt, dt, cls.lower(), th, lo, hi)
            assert res.ap(cls, th, (lo, hi)) == pytest.approx(want, abs=1e-12), (cls, th, lo, hi)
            assert 0.0 <= res.ap(cls, th, (lo, hi)) <= 1.0


@examples(0.1)
@given(distance_scenes(max_scans=2), st.sampled_from([np.nan, np.inf, -np.inf]), st.booleans(), st.data())
def test_distance_ap_refuses_non_finite_values(scenes, bad, in_score, data):
    gt, dt = scenes
    k = [i for i, d in enumerate(dt) if len(d["name"])]
    hypothesis.assume(k)
    s = data.draw(st.sampled_from(k))
    broken = [dict(d) for d in dt]
    if in_score:
        broken[s]["score"] = broken[s]["score"].copy()
        broken[s]["score"][data.draw(st.integers(0, len(broken[s]["score"]) - 1))] = bad
    else:
        broken[s]["boxes_lidar"] = broken[s]["boxes_lidar"].copy()
        row = data.draw(st.integers(0, len(broken[s]["score"]) - 1))
        broken[s]["boxes_lidar"][row, data.draw(st.integers(0, 1))] = bad
    with pytest.raises(ValueError, match="non-finite"):
        distance.evaluate(gt, broken, DIST_CLASSES)
