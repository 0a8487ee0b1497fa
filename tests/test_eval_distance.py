"""rote.eval.distance: nuScenes-devkit's published values and a slow Python
reference of docs/method.md §6.3 on random scenes."""

import json

import numpy as np
import pytest
from _references import ref_ap  # docs/method.md §6.3 with Python loops

from rote.eval import distance

CAR1 = ([1.0, 1.0, 1.0, 4.0, 2.0, 1.5, 0.0], 1.0)
CAR2 = ([3.0, 3.0, 1.0, 4.0, 2.0, 1.5, 0.0], 0.7)


def scan(*boxes, det=False):
    anno = {"name": np.array(["car"] * len(boxes)), "boxes_lidar": np.array([b for b, _ in boxes]).reshape(-1, 7)}
    if det:
        anno["score"] = np.array([s for _, s in boxes], dtype=float)
    return anno


@pytest.mark.parametrize(
    "gt,dt,expected",
    [
        ((CAR1,), (CAR1,), 1.0),
        ((CAR1, CAR2), (CAR1,), 0.4444),
        ((CAR1,), (CAR1, CAR2), 0.9938),
        ((CAR2,), (CAR1, CAR2), 0.2000),
        ((CAR1,), (), 0.0),
        ((), (CAR1,), 0.0),
    ],
)
def test_nuscenes_devkit_values(gt, dt, expected):
    res = distance.evaluate([scan(*gt)], [scan(*dt, det=True)], ["car"], thresholds=(2.0,))
    assert res.ap("car", 2.0, (0, 80)) == pytest.approx(expected, abs=1e-4)
    assert res.ap("Car", 2, "0-30") == pytest.approx(expected, abs=1e-4)  # both within 30 m
    assert res.map((0, 80)) == pytest.approx(expected, abs=1e-4)


# ------------------------------------------------------------ random scenes


def random_scenes(seed, num_scans=40):
    rng = np.random.default_rng(seed)
    gt, dt = [], []
    for _ in range(num_scans):
        n = int(rng.integers(0, 10))
        names = rng.choice(["Car", "Pedestrian", "Cyclist", "Truck"], n)
        boxes = np.column_stack(
            [rng.uniform(-70, 70, (n, 2)), rng.normal(0, 1, n), rng.uniform(0.5, 5, (n, 3)), rng.uniform(-3, 3, n)]
        )
        gt.append({"name": names, "boxes_lidar": boxes})
        keep = rng.random(n) < 0.8
        dboxes = boxes[keep].copy()
        dboxes[:, :2] += rng.normal(0, 1.2, (keep.sum(), 2))
        dnames = names[keep].copy()
        m = int(rng.integers(0, 6))
        fps = np.column_stack([rng.uniform(-70, 70, (m, 2)), np.zeros(m), np.ones((m, 3)), np.zeros(m)])
        dboxes = np.concatenate([dboxes, fps])
        dnames = np.concatenate([dnames, rng.choice(["Car", "Pedestrian"], m)])
        scores = np.round(rng.uniform(0, 1, len(dnames)), 1)  # many ties
        dt.append({"name": dnames, "boxes_lidar": dboxes, "score": scores})
    return gt, dt


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_reference_on_random_scenes(seed):
    gt, dt = random_scenes(seed)
    ranges = ((0, 30), (30, 50), (50, 80), (0, 80))
    res = distance.evaluate(gt, dt, ["Car", "Pedestrian", "Cyclist"], ranges=ranges)
    nonzero = 0
    for cls in ("car", "pedestrian", "cyclist"):
        for th in (0.5, 1, 2, 4):
            for lo, hi in ranges:
                want = ref_ap(gt, dt, cls, th, lo, hi)
                assert res.ap(cls, th, (lo, hi)) == pytest.approx(want, abs=1e-12), (cls, th, lo, hi)
                nonzero += want > 0.05
    assert nonzero > 20
    for lo, hi in ranges:
        want = np.mean([[res.ap(c, t, (lo, hi)) for t in (0.5, 1, 2, 4)] for c in ("Car", "Pedestrian", "Cyclist")])
        assert res.map((lo, hi)) == pytest.approx(want, abs=1e-15)


def test_range_edges_and_output():
    # A box at exactly 30 m belongs to 30-50, not 0-30 (lo <= d < hi).
    b = [30.0, 0.0, 0.0, 4, 2, 1.5, 0]
    res = distance.evaluate([scan((b, 1.0))], [scan((b, 0.9), det=True)], ["Car"])
    assert res.ap("Car", 1, (0, 30)) == 0.0 and res.num_gt("Car", (0, 30)) == 0
    assert res.ap("Car", 1, (30, 50)) == 1.0 and res.num_gt("Car", (30, 50)) == 1
    d = res.to_dict()
    json.dumps(d)
    assert d["ap"]["Car"]["1"]["30-50"] == 1.0 and d["map"]["0-80"] == 1.0
    text = res.table()
    assert "30-50" in text and "AP @0.5 m" in text and "100.0" in text
    assert "\\begin{tabular}" in res.table(fmt="latex")


def test_bad_input():
    g, d = [scan(CAR1)], [scan(CAR1, det=True)]
    with pytest.raises(ValueError, match="classes is empty"):
        distance.evaluate(g, d, [])
    with pytest.raises(ValueError, match="thresholds"):
        distance.evaluate(g, d, ["Car"], thresholds=(0, 1))
    with pytest.raises(ValueError, match="no 'score'"):
        distance.evaluate(g, [scan(CAR1)], ["Car"])
    with pytest.raises(ValueError, match="boxes_lidar"):
        distance.evaluate([{"name": np.array(["Car"])}], d, ["Car"])
    bad = scan(CAR1, det=True)
    bad["boxes_lidar"] = bad["boxes_lidar"][:, :5]
    with pytest.raises(ValueError, match="shape"):
        distance.evaluate(g, [bad], ["Car"])
    bad = scan(CAR1, det=True)
    bad["score"] = np.array([np.nan])
    with pytest.raises(ValueError, match="non-finite"):
        distance.evaluate(g, [bad], ["Car"])
    res = distance.evaluate(g, d, ["Car"])
    with pytest.raises(ValueError, match="not evaluated"):
        res.ap("Car", 3, (0, 80))
    with pytest.raises(ValueError, match="not evaluated"):
        res.ap("Bus", 2, (0, 80))
    with pytest.raises(ValueError, match="not evaluated"):
        res.map((0, 10))
