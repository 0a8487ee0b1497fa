"""rote.training and the `rote train` / `rote predict` commands on a tiny
simulated world: samples, augmentation, ground-truth sampling, the trainer's
artefacts, resume after a crash, and the result format `rote eval` reads."""

import json
import shutil

import numpy as np
import pytest
import torch
import yaml
from test_models import tiny_config

from rote.apps.cli import main
from rote.data import KittiDataset
from rote.data.detections import load_detections
from rote.geometry.boxes import iou_bev, points_in_boxes
from rote.training import DetectionDataset, GTDatabase, augment, collate
from rote.training.data import front_view_mask, scale_objects


@pytest.fixture(scope="module")
def world(kitti_world):
    return kitti_world  # read-only, shared (tests/conftest.py)


@pytest.fixture(scope="module")
def tiny_yaml(tmp_path_factory):
    cfg = tiny_config()
    cfg["train"].update(epochs=2, batch_size=2, log_every=1)
    cfg["data"]["augment"]["gt_sampling"]["per_class"] = {"Car": 6}
    path = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.fixture(scope="module")
def trained(world, tiny_yaml, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "run"
    assert (
        main(
            [
                "train",
                "--config",
                str(tiny_yaml),
                "--dataset",
                str(world),
                "--out",
                str(out),
                "--max-scans",
                "6",
                "--no-progress",
            ]
        )
        == 0
    )
    return out


def test_samples_are_cropped_sampled_and_deterministic(world):
    cfg = tiny_config()
    ds = DetectionDataset(world, cfg, split="train", train=True)
    s = ds[0]
    assert s["points"].shape == (512, 3) and s["points"].dtype == np.float32
    lo, hi = np.array(cfg["data"]["point_range"][:3]), np.array(cfg["data"]["point_range"][3:])
    assert ((s["points"] >= lo) & (s["points"] <= hi)).all()
    assert set(np.unique(s["gt_boxes"][:, 7])) <= {1.0, 2.0, 3.0}
    again = ds[0]
    assert np.array_equal(s["points"], again["points"])
    ds.set_epoch(1)
    assert not np.array_equal(s["points"], ds[0]["points"])
    assert s["point_labels"] is not None and len(s["point_labels"]) == 512
    # Inference samples: no augmentation, points are scan points.
    val = KittiDataset(world, "val")
    inf = DetectionDataset(world, cfg, split="val", train=False)[0]
    assert front_view_mask(inf["points"], val.calib(inf["frame_id"])).all()
    assert np.isin(inf["points"][:, 0], val.points(inf["frame_id"])[:, 0]).all()


def test_point_side_data_follow_their_points(world, tmp_path):
    """PP-scores and point labels are sampled with the points they belong to."""
    root = tmp_path / "w"
    shutil.copytree(world, root)
    kd = KittiDataset(root, "train")
    (root / "ppscore").mkdir()
    for fid in kd.frame_ids:
        p = kd.points(fid)
        np.save(root / "ppscore" / f"{fid}.npy", (np.abs(p[:, 0]) % 1).astype(np.float32))
    s = DetectionDataset(root, tiny_config(), split="train", train=False, use_ppscore=True)[1]
    assert np.allclose(s["ppscore"], np.abs(s["points"][:, 0]) % 1, atol=1e-6)
    raw = kd.points(s["frame_id"])
    cls = kd.point_labels(s["frame_id"])[0]
    by_x = dict(zip(raw[:, 0].tolist(), cls.tolist()))
    assert all(by_x[x] == c for x, c in zip(s["points"][:, 0].tolist(), s["point_labels"].tolist()))
    with pytest.raises(FileNotFoundError, match="PP-scores"):
        DetectionDataset(world, tiny_config(), split="train", train=True, use_ppscore=True)


def test_augment_moves_points_and_boxes_together():
    rng = np.random.default_rng(0)
    boxes = np.array([[10.0, 3.0, -1.0, 4.0, 1.7, 1.5, 0.3], [20.0, -5.0, -1.0, 0.8, 0.6, 1.7, -2.0]])
    pts = np.concatenate([rng.uniform([0, -10, -2], [30, 10, 0], (3000, 3))]).astype(np.float32)
    before = points_in_boxes(pts, boxes)
    cfg = {"flip": True, "rotation": 0.785, "scaling": [0.95, 1.05]}
    for seed in range(5):
        p2, b2 = augment(pts, boxes, cfg, np.random.default_rng(seed))
        assert np.array_equal(points_in_boxes(p2, b2), before)
        assert np.allclose(
            np.linalg.norm(b2[:, :2], axis=1) / np.linalg.norm(boxes[:, :2], axis=1), b2[0, 3] / boxes[0, 3]
        )


def _scaled_reference(points, boxes, f):
    """Random object scaling point by point, in each box's own frame."""
    out = points.astype(np.float64).copy()
    owner = points_in_boxes(points, boxes)
    for i in np.flatnonzero(owner >= 0):
        x, y, z, dx, dy, dz, h = boxes[owner[i]]
        c, s = np.cos(h), np.sin(h)
        px, py = out[i, 0] - x, out[i, 1] - y
        lx, ly = c * px + s * py, -s * px + c * py  # box frame
        lx, ly = lx * f[owner[i]], ly * f[owner[i]]
        out[i, 0], out[i, 1] = x + c * lx - s * ly, y + s * lx + c * ly
        out[i, 2] = (z - dz / 2) + (out[i, 2] - (z - dz / 2)) * f[owner[i]]
    return out


def test_object_scaling_matches_a_per_point_reference():
    rng = np.random.default_rng(1)
    boxes = np.array(
        [
            [10.0, 3.0, -1.0, 4.0, 1.7, 1.5, 0.3],
            [20.0, -5.0, -1.0, 0.8, 0.6, 1.7, -2.0],
            [14.2, 3.0, -1.0, 4.0, 1.7, 1.5, 0.0],  # 4 cm behind box 0
            [30.0, 8.0, -1.2, 4.2, 1.8, 1.6, 2.5],
        ]
    )
    pts = rng.uniform([0, -10, -2.5], [35, 12, 0.5], (6000, 3)).astype(np.float32)
    pts = np.concatenate([pts, boxes[:, :3].astype(np.float32)])  # a point exactly at each centre
    before = points_in_boxes(pts, boxes)
    kept = 0
    for seed in range(6):
        p2, b2 = scale_objects(pts, boxes, [0.7, 1.3], np.random.default_rng(seed))
        f = b2[:, 3] / boxes[:, 3]
        assert np.allclose(b2[:, 3:6], boxes[:, 3:6] * f[:, None])  # one factor per box, all three sizes
        assert np.allclose(b2[:, 2] - b2[:, 5] / 2, boxes[:, 2] - boxes[:, 5] / 2)  # still on the ground
        assert np.array_equal(b2[:, [0, 1, 6]], boxes[:, [0, 1, 6]])
        iou = iou_bev(b2, b2)
        assert np.allclose(iou[~np.eye(len(b2), dtype=bool)], 0)  # a grown box never overlaps another
        kept += f[0] == 1 or f[2] == 1
        assert np.allclose(p2, _scaled_reference(pts, boxes, f), atol=1e-4)
        assert np.array_equal(points_in_boxes(p2, b2)[before >= 0], before[before >= 0])
        assert np.array_equal(p2[before < 0], pts[before < 0])
    assert kept > 0
    same, sb = scale_objects(pts, boxes, [1.0, 1.0], rng)
    assert same is pts and sb is boxes
    empty, eb = scale_objects(pts, np.zeros((0, 7)), [0.8, 1.2], rng)
    assert empty is pts and len(eb) == 0


def test_gt_sampling_adds_objects_without_overlap(world):
    kd = KittiDataset(world, "train")
    db = GTDatabase.build(kd, ["Car", "Pedestrian", "Cyclist"], progress=False)
    assert len(db) > 0 and all(len(e["points"]) > 0 for e in db.entries)
    cfg = tiny_config()
    cfg["data"]["augment"].update(flip=False, rotation=0.0, scaling=[1.0, 1.0])
    cfg["data"]["augment"]["gt_sampling"]["per_class"] = {"Car": 12}
    cfg["data"]["augment"]["gt_sampling"]["min_points"] = {"Car": 1}
    plain = DetectionDataset(world, cfg, split="train", train=True)
    sampled = DetectionDataset(world, cfg, split="train", train=True, gt_database=db)
    grew = 0
    for i in range(len(plain)):
        a, b = plain[i], sampled[i]
        cars = b["gt_boxes"][b["gt_boxes"][:, 7] == 1]
        assert len(b["gt_boxes"]) >= len(a["gt_boxes"])
        grew += len(b["gt_boxes"]) - len(a["gt_boxes"])
        iou = iou_bev(cars[:, :7], cars[:, :7])
        assert np.allclose(iou[~np.eye(len(cars), dtype=bool)], 0)
    assert grew > 0


def test_collate_pads_boxes():
    s1 = {
        "frame_id": "a",
        "points": np.zeros((4, 3), np.float32),
        "gt_boxes": np.ones((2, 8), np.float32),
        "ppscore": np.zeros(4, np.float32),
        "point_labels": None,
    }
    s2 = dict(s1, frame_id="b", gt_boxes=np.zeros((0, 8), np.float32))
    b = collate([s1, s2])
    assert b["gt_boxes"].shape == (2, 2, 8) and (b["gt_boxes"][1] == 0).all()
    assert b["ppscore"].shape == (2, 4) and "point_labels" not in b and b["frame_ids"] == ["a", "b"]


def test_train_writes_artefacts(trained):
    for name in (
        "config.yaml",
        "log.jsonl",
        "model.pt",
        "losses.png",
        "gt_database.pkl",
        "checkpoints/epoch_001.pt",
        "checkpoints/epoch_002.pt",
    ):
        assert (trained / name).is_file(), name
    recs = [json.loads(line) for line in (trained / "log.jsonl").read_text().splitlines()]
    epochs = [r for r in recs if r["event"] == "epoch"]
    assert [r["epoch"] for r in epochs] == [1, 2]
    iters = [r for r in recs if r["event"] == "iter"]
    assert len(iters) == 6 and all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in iters)
    lrs = [r["lr"] for r in iters]
    assert max(lrs) <= 1.5e-3 + 1e-12 and lrs[0] < max(lrs)  # one-cycle warm-up
    ckpt = torch.load(trained / "checkpoints" / "epoch_002.pt", weights_only=False)
    assert ckpt["epoch"] == 2 and {"model", "optimizer", "scheduler", "config"} <= set(ckpt)
    from rote.models import PointRCNN

    final = PointRCNN.from_checkpoint(trained / "model.pt").state_dict()
    last = PointRCNN.from_checkpoint(trained / "checkpoints" / "epoch_002.pt").state_dict()
    assert all(torch.equal(final[k], last[k]) for k in final)


def test_resume_after_a_crash_gives_the_same_model(trained, world, tiny_yaml, tmp_path):
    crashed = tmp_path / "crashed"
    shutil.copytree(trained, crashed)
    (crashed / "model.pt").unlink()
    (crashed / "checkpoints" / "epoch_002.pt").unlink()  # died during epoch 2
    assert (
        main(
            [
                "train",
                "--config",
                str(tiny_yaml),
                "--dataset",
                str(world),
                "--out",
                str(crashed),
                "--max-scans",
                "6",
                "--no-progress",
            ]
        )
        == 0
    )
    starts = [json.loads(line) for line in (crashed / "log.jsonl").read_text().splitlines() if '"start"' in line]
    assert starts[-1]["epoch"] == 1
    a = torch.load(trained / "model.pt", weights_only=False)["model"]
    b = torch.load(crashed / "model.pt", weights_only=False)["model"]
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-5) for k in a)
    # A different config in the same folder is refused.
    assert main(["train", "--config", "small", "--dataset", str(world), "--out", str(crashed), "--no-progress"]) == 2


def test_predict_writes_openpcdet_results_that_eval_reads(trained, world, tmp_path, capsys):
    out = tmp_path / "result.pkl"
    assert (
        main(
            [
                "predict",
                "--ckpt",
                str(trained / "model.pt"),
                "--dataset",
                str(world),
                "--split",
                "val",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    dets = load_detections(out)
    ids = KittiDataset(world, "val").frame_ids
    assert [d["frame_id"] for d in dets] == ids
    for d in dets:
        n = len(d["name"])
        assert d["boxes_lidar"].shape == (n, 7) and d["score"].shape == (n,)
        assert d["dimensions"].shape == (n, 3) and d["location"].shape == (n, 3) and d["bbox"].shape == (n, 4)
        assert set(d["name"]) <= {"Car", "Pedestrian", "Cyclist"}
        assert ((d["score"] >= 0.1) & (d["score"] <= 1)).all()
        if n:  # camera fields agree with the LiDAR boxes
            calib = KittiDataset(world, "val").calib(d["frame_id"])
            back = calib.boxes_camera_to_lidar(d["location"], d["dimensions"][:, [1, 2, 0]], d["rotation_y"])
            assert np.allclose(back[:, :6], d["boxes_lidar"][:, :6], atol=1e-4)
    capsys.readouterr()
    assert main(["eval", "--gt", str(world / "label_2"), "--det", str(out), "--by-range", "--classes", "Car"]) == 0
    assert "AP_BEV" in capsys.readouterr().out


def test_cli_errors(world, tmp_path, capsys):
    assert main(["train", "--dataset", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert main(["train", "--config", "huge", "--dataset", str(world), "--out", str(tmp_path / "o")]) == 2
    assert main(["train", "--dataset", str(world), "--out", str(tmp_path / "o2"), "--fbs", "--no-progress"]) == 2
    assert "PP-scores" in capsys.readouterr().err
    assert (
        main(["predict", "--ckpt", str(tmp_path / "no.pt"), "--dataset", str(world), "--out", str(tmp_path / "r.pkl")])
        == 2
    )
