"""rote.eval.kitti against a slow, direct reimplementation of the rules in
docs/method.md §6.1 (shapely overlaps, Python loops) on random scenes,
plus closed-form cases, readers and the `rote eval` command."""

import json
import math
import pickle

import numpy as np
import pytest

shapely = pytest.importorskip("shapely")

from _references import Reference, to_anno  # noqa: E402  (the slow reference)

from rote.apps import cli  # noqa: E402
from rote.eval import annotations as io  # noqa: E402
from rote.eval import kitti

CLASSES = ("Car", "Pedestrian", "Cyclist")
STRICT = {"car": 0.7, "pedestrian": 0.5, "cyclist": 0.5}
LOOSE_3D = {"car": 0.5, "pedestrian": 0.25, "cyclist": 0.25}


# ------------------------------------------------------------ random scenes


def random_scenes(seed, num_scans=30, max_gt=12):
    rng = np.random.default_rng(seed)
    names = [
        "Car",
        "Car",
        "Car",
        "Pedestrian",
        "Pedestrian",
        "Cyclist",
        "Van",
        "Person_sitting",
        "Truck",
        "DontCare",
        "car",
    ]
    size = {
        "Car": (4.0, 1.6, 1.8),
        "Van": (5.0, 2.2, 2.0),
        "Truck": (9.0, 3.0, 2.5),
        "Pedestrian": (0.8, 1.8, 0.6),
        "Person_sitting": (0.8, 1.2, 0.6),
        "Cyclist": (1.8, 1.7, 0.6),
    }
    gts, dts = [], []
    for _ in range(num_scans):
        n = int(rng.integers(0, max_gt + 1))
        rows = []
        for _ in range(n):
            name = str(rng.choice(names))
            if name == "DontCare":
                x1, y1 = rng.uniform(0, 1000), rng.uniform(100, 300)
                rows.append(
                    dict(
                        name=name,
                        trunc=-1.0,
                        occ=-1.0,
                        alpha=-10.0,
                        bbox=[x1, y1, x1 + rng.uniform(10, 120), y1 + rng.uniform(10, 80)],
                        dims=[-1.0, -1.0, -1.0],
                        loc=[-1000.0, -1000.0, -1000.0],
                        ry=-10.0,
                    )
                )
                continue
            l, h, w = np.array(size[name.capitalize() if name == "car" else name]) * rng.uniform(0.85, 1.15, 3)
            z = float(rng.choice([rng.uniform(2, 85), 30.0, 50.0, 80.0], p=[0.85, 0.05, 0.05, 0.05]))
            x = rng.uniform(-0.6, 0.6) * z
            bh = float(rng.choice([rng.uniform(8, 120), rng.uniform(45, 150), 25.0, 40.0], p=[0.4, 0.4, 0.1, 0.1]))
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 250)
            trunc = float(
                rng.choice([0.0, 0.1, 0.15, 0.2, 0.3, 0.45, 0.5, 0.7], p=[0.4, 0.1, 0.1, 0.1, 0.1, 0.1, 0.05, 0.05])
            )
            rows.append(
                dict(
                    name=name,
                    trunc=trunc,
                    occ=float(rng.choice(4, p=[0.5, 0.25, 0.15, 0.1])),
                    alpha=rng.uniform(-np.pi, np.pi),
                    bbox=[x1, y1, x1 + bh * rng.uniform(0.5, 2), y1 + bh],
                    dims=[l, h, w],
                    loc=[x, rng.uniform(1.2, 2.0), z],
                    ry=rng.uniform(-np.pi, np.pi),
                )
            )
        # Two ground truths sharing a box now and then (a detection can only take one).
        if rows and rng.random() < 0.3 and rows[0]["name"] != "DontCare":
            rows.append(dict(rows[0]))
        det = []
        for r in rows:
            if r["name"] == "DontCare" or rng.random() < 0.2:
                continue
            name = r["name"] if rng.random() < 0.85 else str(rng.choice(["Car", "Pedestrian", "Cyclist"]))
            jit = 0.2 if name.lower() == "car" else 0.06
            loc = np.array(r["loc"]) + rng.normal(0, jit, 3)
            bbox = np.array(r["bbox"]) + rng.normal(0, 4, 4)
            det.append(
                dict(
                    name=name,
                    alpha=r["alpha"] + rng.normal(0, 0.3),
                    bbox=bbox,
                    dims=np.array(r["dims"]) * rng.uniform(0.9, 1.1, 3),
                    loc=loc,
                    ry=r["ry"] + rng.normal(0, 0.15),
                    score=round(rng.uniform(0.05, 1.0), 2),
                )
            )
            if rng.random() < 0.15:  # a duplicate detection
                det.append(dict(det[-1], score=round(rng.uniform(0.05, 1.0), 2)))
        for _ in range(int(rng.integers(0, 6))):  # false positives, some near real boxes
            z = rng.uniform(2, 85)
            base = rows[int(rng.integers(len(rows)))] if rows and rng.random() < 0.5 else None
            loc = (
                (np.array(base["loc"]) + rng.normal(0, 1.5, 3))
                if base and base["name"] != "DontCare"
                else np.array([rng.uniform(-0.6, 0.6) * z, 1.6, z])
            )
            bh = rng.uniform(8, 120)
            x1, y1 = rng.uniform(0, 1100), rng.uniform(100, 250)
            det.append(
                dict(
                    name=str(rng.choice(["Car", "Pedestrian", "Cyclist"])),
                    alpha=rng.uniform(-3, 3),
                    bbox=[x1, y1, x1 + bh, y1 + bh],
                    dims=[rng.uniform(0.5, 4.5), 1.6, rng.uniform(0.5, 2)],
                    loc=loc,
                    ry=rng.uniform(-3, 3),
                    score=round(rng.uniform(0.05, 1.0), 2),
                )
            )
        gts.append(to_anno(rows, False))
        dts.append(to_anno(det, True))
    return gts, dts


@pytest.fixture(scope="module")
def scenes():
    gts, dts = random_scenes(0)
    return gts, dts, Reference(gts, dts)


def _min_overlap(metric, cls, overlap):
    if overlap == "strict" or metric in ("bbox", "aos"):
        return STRICT[cls]
    return LOOSE_3D[cls]


def test_overlap_matrices_match_reference(scenes):
    from rote import _core

    gts, dts, ref = scenes
    gc = np.array([len(g["name"]) for g in gts])
    dc = np.array([len(d["name"]) for d in dts])
    cam = lambda annos, sign=1: np.concatenate(  # noqa: E731
        [np.column_stack([a["location"], a["dimensions"], sign * a["rotation_y"]]) for a in annos]
    )
    bev, d3 = _core.eval_camera_box_overlaps(cam(gts), cam(dts), gc, dc, True, True, 0)
    iou, over = _core.eval_image_box_overlaps(
        np.concatenate([g["bbox"] for g in gts]), np.concatenate([d["bbox"] for d in dts]), gc, dc, 0
    )
    flat = lambda mats: np.concatenate([m.ravel() for m in mats])  # noqa: E731
    np.testing.assert_allclose(bev, flat(ref.ov["bev"]), atol=1e-10)
    np.testing.assert_allclose(d3, flat(ref.ov["3d"]), atol=1e-10)
    np.testing.assert_allclose(iou, flat(ref.ov["bbox"]), atol=1e-12)
    np.testing.assert_allclose(over, flat(ref.dc), atol=1e-12)
    assert (bev > 0.5).sum() > 50
    # The rotation sense matters: mirrored yaws give other overlaps.
    bev_mirror, _ = _core.eval_camera_box_overlaps(cam(gts, -1), cam(dts), gc, dc, True, False, 0)
    assert np.abs(bev_mirror - bev).max() > 0.1


@pytest.mark.parametrize("level", ["easy", "moderate", "hard"])
def test_difficulty_ap_matches_reference(scenes, level):
    gts, dts, ref = scenes
    res = kitti.evaluate(gts, dts)
    checked_nonzero = 0
    for cls in ("car", "pedestrian", "cyclist"):
        statuses = [ref.difficulty_status(g, d, cls, level) for g, d in zip(gts, dts)]
        for metric in ("bbox", "bev", "3d", "aos"):
            for overlap in ("strict", "loose"):
                want = ref.ap(metric, cls, statuses, _min_overlap(metric, cls, overlap))
                for rp in (11, 40):
                    got = res.ap(metric, cls.capitalize(), level, recall_points=rp, overlap=overlap)
                    assert got == pytest.approx(want[rp], abs=1e-4), (metric, cls, overlap, rp)
                    checked_nonzero += want[rp] > 1.0
    assert checked_nonzero > 20  # the scenes give real, non-trivial APs


@pytest.mark.parametrize("convention", ["remove", "ignore"])
def test_range_ap_matches_reference(scenes, convention):
    gts, dts, ref = scenes
    ranges = ((0, 30), (30, 50), (50, 80), (0, 80))
    res = kitti.evaluate_by_range(gts, dts, ranges=ranges, convention=convention)
    checked_nonzero = 0
    for cls in ("car", "pedestrian", "cyclist"):
        for lo, hi in ranges:
            statuses = [ref.range_status(g, d, cls, lo, hi, convention) for g, d in zip(gts, dts)]
            for metric in ("bev", "3d"):
                for overlap in ("strict", "loose"):
                    want = ref.ap(metric, cls, statuses, _min_overlap(metric, cls, overlap))
                    for rp in (11, 40):
                        got = res.ap(metric, cls, (lo, hi), recall_points=rp, overlap=overlap)
                        assert got == pytest.approx(want[rp], abs=1e-4), (metric, cls, lo, hi, overlap, rp)
                        checked_nonzero += want[rp] > 1.0
    assert checked_nonzero > 20


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_more_random_scenes(seed):
    gts, dts = random_scenes(seed, num_scans=20, max_gt=16)
    ref = Reference(gts, dts)
    res = kitti.evaluate(gts, dts)
    rr = kitti.evaluate_by_range(gts, dts, convention="ignore", ranges=((0, 40), (40, 80)))
    for cls in ("car", "pedestrian", "cyclist"):
        for level in ("moderate", "hard"):
            statuses = [ref.difficulty_status(g, d, cls, level) for g, d in zip(gts, dts)]
            for metric in ("bbox", "bev", "3d", "aos"):
                for overlap in ("strict", "loose"):
                    want = ref.ap(metric, cls, statuses, _min_overlap(metric, cls, overlap))
                    for rp in (11, 40):
                        got = res.ap(metric, cls, level, recall_points=rp, overlap=overlap)
                        assert got == pytest.approx(want[rp], abs=1e-4), (metric, cls, level, overlap, rp)
        for lo, hi in ((0, 40), (40, 80)):
            statuses = [ref.range_status(g, d, cls, lo, hi, "ignore") for g, d in zip(gts, dts)]
            want = ref.ap("3d", cls, statuses, _min_overlap("3d", cls, "loose"))
            assert rr.ap("3d", cls, (lo, hi), overlap="loose") == pytest.approx(want[40], abs=1e-4)


# --------------------------------------------------------- closed forms


def perfect_scene(n_boxes, rng, yaw=True):
    rows = []
    for k in range(n_boxes):
        rows.append(
            dict(
                name="Car",
                trunc=0.0,
                occ=0.0,
                alpha=0.3,
                bbox=[10.0 * k, 100, 10.0 * k + 60, 160],
                dims=[3.9, 1.56, 1.6],
                loc=[rng.uniform(-15, 15), 1.7, 5.0 + 7.0 * k],
                ry=rng.uniform(-np.pi, np.pi) if yaw else 0.0,
            )
        )
    return rows


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 13, 39, 40])
def test_perfect_detection_small_n(n):
    rng = np.random.default_rng(n)
    rows = perfect_scene(n, rng)
    # Spread the boxes over scans; detections are the ground truth itself.
    gts = [to_anno(rows[k::3], False) for k in range(3)]
    dts = [to_anno([dict(r, score=rng.uniform(0.1, 1)) for r in rows[k::3]], True) for k in range(3)]
    res = kitti.evaluate(gts, dts, classes=("Car",))
    for metric in ("bbox", "bev", "3d", "aos"):
        assert res.ap(metric, "Car", "easy") == pytest.approx(100 * (n - 1) / 40, abs=1e-9)
        assert res.ap(metric, "Car", "easy", recall_points=11) == pytest.approx(100 * math.ceil(n / 4) / 11, abs=1e-9)
    rr = kitti.evaluate_by_range(gts, dts, classes=("Car",), ranges=((0, 1000),))
    assert rr.ap("3d", "Car", (0, 1000)) == pytest.approx(100 * (n - 1) / 40, abs=1e-9)


def test_ground_truth_as_detection_scores_100_at_any_yaw():
    # The float32 evaluator scores such a check at about 50 (identical rotated
    # boxes get IoU 0); double-precision IoU gets every box.
    rng = np.random.default_rng(7)
    gts, dts = [], []
    for _ in range(20):
        rows = perfect_scene(5, rng)
        for r in rows:
            r["loc"][0] += 1e3 * rng.uniform(-1, 1)  # far from the origin as well
        gts.append(to_anno(rows, False))
        dts.append(to_anno([dict(r, score=1.0) for r in rows], True))
    res = kitti.evaluate(gts, dts, classes=("Car",))
    for metric in ("bbox", "bev", "3d", "aos"):
        for rp in (11, 40):
            assert res.ap(metric, "Car", "moderate", recall_points=rp) == pytest.approx(100.0, abs=1e-9)


def test_thresholds_selection_and_empty_class():
    gts, dts = random_scenes(3, num_scans=5)
    res = kitti.evaluate(gts, dts, classes=("Car", "Truck"))
    # Trucks in the ground truth but no Truck detections: AP 0.
    assert res.num_gt("Truck", "hard") > 0 and res.ap("3d", "Truck", "hard") == 0.0
    curve = res.curve("3d", "Car", "moderate")
    assert len(curve["thresholds"]) <= 41
    assert np.all(np.diff(curve["thresholds"]) <= 0)
    assert np.all(np.diff(curve["precision"]) <= 1e-15)  # envelope is non-increasing
    empty = [to_anno([], False) for _ in range(3)]
    res = kitti.evaluate(empty, [to_anno([], True) for _ in range(3)])
    assert res.ap("bev", "Car", "easy") == 0.0 and res.num_gt("Car", "easy") == 0


# ------------------------------------------------------------- API shape


def test_result_api(scenes):
    gts, dts, _ = scenes
    res = kitti.evaluate(gts, dts)
    d = res.to_dict()
    json.dumps(d)
    assert d["ap"]["R40"]["strict"]["3d"]["Car"]["moderate"] == res.ap("3d", "Car", "moderate")
    assert d["ap"]["R11"]["loose"]["bev"]["Cyclist"]["hard"] == res.ap(
        "bev", "Cyclist", "hard", recall_points=11, overlap="loose"
    )
    text = res.table()
    assert "Car" in text and "moderate" in text and f"{res.ap('3d', 'Car', 'moderate'):.1f}" in text
    assert res.table(fmt="latex").count(r"\\") >= 9
    assert res.table(fmt="markdown").count("|---:") == 9
    rr = kitti.evaluate_by_range(gts, dts)
    assert rr.ap("bev", "Car", "0-30") == rr.ap("bev", "car", (0, 30))
    table = rr.table()
    for label in ("0-30", "30-50", "50-80", "0-80", "Pedestrian", "AP_BEV", "AP_3D"):
        assert label in table
    d = rr.to_dict()
    json.dumps(d)
    assert d["convention"] == "remove" and d["ranges"] == ["0-30", "30-50", "50-80", "0-80"]


def test_bad_input(scenes):
    gts, dts, _ = scenes
    res = kitti.evaluate(gts, dts)
    with pytest.raises(ValueError, match="unknown class"):
        kitti.evaluate(gts, dts, classes=("Car", "Bus"))
    with pytest.raises(ValueError, match="metric"):
        res.ap("2d", "Car", "easy")
    with pytest.raises(ValueError, match="difficulty"):
        res.ap("3d", "Car", "medium")
    with pytest.raises(ValueError, match="recall_points"):
        res.ap("3d", "Car", "easy", recall_points=20)
    with pytest.raises(ValueError, match="overlap"):
        res.ap("3d", "Car", "easy", overlap="tight")
    with pytest.raises(ValueError, match="not evaluated"):
        kitti.evaluate(gts, dts, classes=("Car",)).ap("3d", "Cyclist", "easy")
    with pytest.raises(ValueError, match="same scans"):
        kitti.evaluate(gts, dts[:-1])
    with pytest.raises(ValueError, match="empty"):
        kitti.evaluate([], [])
    bad = [dict(d) for d in dts]
    del bad[2]["score"]
    with pytest.raises(ValueError, match=r"dt_annos\[2\] has no 'score'"):
        kitti.evaluate(gts, bad)
    bad = [dict(d) for d in dts]
    k = next(i for i, d in enumerate(bad) if len(d["name"]))
    bad[k]["location"] = bad[k]["location"].copy()
    bad[k]["location"][0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        kitti.evaluate(gts, bad)
    bad = [dict(d) for d in dts]
    bad[k]["bbox"] = bad[k]["bbox"][:, :3]
    with pytest.raises(ValueError, match="shape"):
        kitti.evaluate(gts, bad)
    with pytest.raises(ValueError, match="convention"):
        kitti.evaluate_by_range(gts, dts, convention="drop")
    with pytest.raises(ValueError, match="lo < hi"):
        kitti.evaluate_by_range(gts, dts, ranges=((30, 0),))
    with pytest.raises(ValueError, match="not evaluated"):
        kitti.evaluate_by_range(gts, dts).ap("3d", "Car", (0, 40))
    with pytest.raises(ValueError, match="gt_annos must be a list"):
        kitti.evaluate(gts[0], dts[0])


# ---------------------------------------------------------- readers + CLI


def write_label_dir(path, annos, with_score):
    path.mkdir()
    for k, a in enumerate(annos):
        lines = []
        for i in range(len(a["name"])):
            l, h, w = a["dimensions"][i]
            vals = [
                a["truncated"][i] if "truncated" in a else 0.0,
                a["occluded"][i] if "occluded" in a else 0,
                a["alpha"][i],
                *a["bbox"][i],
                h,
                w,
                l,
                *a["location"][i],
                a["rotation_y"][i],
            ]
            if with_score:
                vals.append(a["score"][i])
            lines.append(" ".join([a["name"][i]] + [repr(float(v)) for v in vals]))
        (path / f"{k:06d}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))


def test_label_dir_and_pkl_readers_round_trip(tmp_path, scenes):
    gts, dts, _ = scenes
    write_label_dir(tmp_path / "gt", gts, False)
    write_label_dir(tmp_path / "det", dts, True)
    gt_read = io.read_label_dir(tmp_path / "gt")
    det_read = io.read_label_dir(tmp_path / "det")
    assert len(gt_read) == len(gts) and gt_read[3]["frame_id"] == "000003"
    for a, b in zip(gts, gt_read):
        np.testing.assert_array_equal(a["name"], b["name"])
        for f in ("bbox", "dimensions", "location", "rotation_y", "truncated", "occluded", "alpha"):
            np.testing.assert_allclose(a[f], b[f], err_msg=f)
    for a, b in zip(dts, det_read):
        np.testing.assert_allclose(a["score"], b["score"])
    direct = kitti.evaluate_by_range(gts, dts).to_dict()
    assert kitti.evaluate_by_range(gt_read, det_read).to_dict() == direct
    # OpenPCDet result.pkl: a shuffled subset of scans, matched by frame_id.
    order = [5, 1, 9, 0]
    result = [dict(dts[k], frame_id=f"{k:06d}", boxes_lidar=io.camera_to_lidar_approx(dts[k])) for k in order]
    with open(tmp_path / "result.pkl", "wb") as f:
        pickle.dump(result, f)
    pk = io.read_result_pkl(tmp_path / "result.pkl")
    g, d = io.align(gt_read, pk)
    assert [x["frame_id"] for x in g] == ["000005", "000001", "000009", "000000"]
    want = kitti.evaluate([gts[k] for k in order], [dts[k] for k in order]).to_dict()
    assert kitti.evaluate(g, d).to_dict() == want


def test_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        io.read_label_dir(tmp_path / "missing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "000000.txt").write_text("Car 0 0 0 1 2 3\n")
    with pytest.raises(ValueError, match="000000.txt:1: expected 15 fields"):
        io.read_label_dir(tmp_path / "bad")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .txt"):
        io.read_label_dir(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="frame '000001'"):
        io.read_label_dir(tmp_path / "bad", ids=["000001"])
    (tmp_path / "x.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="not a readable pickle"):
        io.read_result_pkl(tmp_path / "x.pkl")
    with pytest.raises(ValueError, match="frame '7'"):
        io.align([{"name": [], "frame_id": "1"}], [{"name": [], "frame_id": "7"}])


def test_cli_eval(tmp_path, scenes, capsys):
    gts, dts, _ = scenes
    write_label_dir(tmp_path / "gt", gts, False)
    write_label_dir(tmp_path / "det", dts, True)
    rc = cli.main(
        [
            "eval",
            "--gt",
            str(tmp_path / "gt"),
            "--det",
            str(tmp_path / "det"),
            "--by-range",
            "--json",
            str(tmp_path / "out.json"),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0
    assert "0-30" in out and "Car" in out
    saved = json.loads((tmp_path / "out.json").read_text())
    assert saved == json.loads(json.dumps(kitti.evaluate_by_range(gts, dts).to_dict()))
    rc = cli.main(["eval", "--gt", str(tmp_path / "gt"), "--det", str(tmp_path / "det")])
    assert rc == 0 and "moderate" in capsys.readouterr().out
    result = [dict(dts[k], frame_id=f"{k:06d}") for k in range(len(dts))]
    with open(tmp_path / "result.pkl", "wb") as f:
        pickle.dump(result, f)
    rc = cli.main(
        [
            "eval",
            "--gt",
            str(tmp_path / "gt"),
            "--det",
            str(tmp_path / "result.pkl"),
            "--metric",
            "distance",
            "--json",
            str(tmp_path / "d.json"),
        ]
    )
    assert rc == 0 and "AP @2 m" in capsys.readouterr().out
    assert json.loads((tmp_path / "d.json").read_text())["metric"] == "distance"
    rc = cli.main(["eval", "--gt", str(tmp_path / "nope"), "--det", str(tmp_path / "det")])
    assert rc == 2 and "error" in capsys.readouterr().err
