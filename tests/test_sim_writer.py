"""`rote simulate`: the written dataset (layout, consistency, determinism, resume)."""

import dataclasses
import hashlib

import numpy as np
import pytest

from rote.apps.cli import main
from rote.data import KittiDataset, read_calib, read_labels, read_traversals
from rote.sim import get_preset, simulate
from rote.sim.writer import FILES


def tiny_preset(**kw):
    p = get_preset("lyft-like")
    lidar = dataclasses.replace(p.lidar, azimuth_steps=kw.pop("azimuth_steps", 400))
    return get_preset(
        p,
        route_length=kw.pop("route_length", 90.0),
        traversals=kw.pop("traversals", 3),
        lidar=lidar,
        val_fraction=0.3,
        split_gap=20.0,
        **kw,
    )


def digest(root):
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("sim") / "tiny"
    res = simulate(root, tiny_preset(), seed=3, workers=1, progress=False)
    return root, res


def test_layout_and_consistency(dataset):
    root, res = dataset
    travs = read_traversals(root / "traversals.json")
    assert len(travs) == 3 and res.frames == len(travs.frames) == res.written and res.skipped == 0
    assert travs.frames == [f"{i:06d}" for i in range(res.frames)]
    for d, ext in FILES:
        assert sorted(p.name for p in (root / d).iterdir()) == [f"{f}{ext}" for f in travs.frames]
    ds = KittiDataset(root)
    ds.check(("velodyne", "calib", "label_2", "poses", "point_labels"))
    n_labels = 0
    for f in travs.frames[::3]:
        fr = ds[f]
        assert fr.points.dtype == np.float32 and fr.points.shape[1] == 4 and len(fr.points) > 1000
        assert len(fr.point_labels[0]) == len(fr.points)
        t, k = travs.locate(f)
        np.testing.assert_allclose(fr.pose[:3, 3], travs[t].positions[k], atol=1e-3)
        # Labels: front camera only, boxes consistent with the calibration.
        calib = read_calib(ds.path("calib", f))
        labels = read_labels(ds.path("label_2", f))
        n_labels += len(labels)
        assert set(labels.names) <= {"Car", "Pedestrian", "Cyclist"}
        assert (labels.location[:, 2] > 0).all()
        assert ((labels.bbox[:, 0] >= 0) & (labels.bbox[:, 2] <= 1223) & (labels.bbox[:, 3] <= 1023)).all()
        assert ((labels.truncated >= 0) & (labels.truncated <= 1)).all() and set(labels.occluded) <= {0, 1, 2}
        assert fr.boxes.shape == (len(labels), 7)
        np.testing.assert_allclose(fr.boxes, labels.boxes_lidar(calib))
    assert n_labels > 10


def test_label_boxes_hold_their_objects_points(dataset):
    """Every object with points in the camera's view has a label whose LiDAR
    box holds its points, and label boxes hold mostly object points."""
    root, _ = dataset
    ds = KittiDataset(root)
    checked = 0
    for f in ds.frame_ids[::2]:
        fr = ds[f]
        cls, inst = fr.point_labels
        pts = fr.points[:, :3].astype(float)
        inside = []
        for b in fr.boxes:
            c, s = np.cos(b[6]), np.sin(b[6])
            dx, dy = pts[:, 0] - b[0], pts[:, 1] - b[1]
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            inside.append(
                (np.abs(lx) <= b[3] / 2 + 0.05)
                & (np.abs(ly) <= b[4] / 2 + 0.05)
                & (np.abs(pts[:, 2] - b[2]) <= b[5] / 2 + 0.05)
            )
        inside = np.array(inside).reshape(len(fr.boxes), len(pts))
        for b, box_in in zip(fr.boxes, inside):
            obj = box_in & (cls >= 10)
            lifted = box_in & (pts[:, 2] > b[2] - b[5] / 2 + 0.1)  # above the ground it stands on
            if lifted.sum() >= 10:
                assert obj[lifted].mean() > 0.8
        uv, depth = fr.calib.rect_to_image(fr.calib.lidar_to_rect(pts))
        for i in np.unique(inst[cls >= 10]):
            mine = (inst == i) & (cls >= 10)
            if mine.sum() < 30:
                continue
            centre = pts[mine].mean(axis=0)
            in_view = (depth[mine] > 1).all() and (uv[mine, 0] > 50).all() and (uv[mine, 0] < 1170).all()
            if not in_view or np.hypot(*centre[:2]) > 70:
                continue
            checked += 1
            assert len(fr.boxes) and inside[:, mine].mean(axis=1).max() > 0.95, f"scan {f}, instance {i}"
    assert checked > 5


def test_splits_are_geographically_disjoint(dataset):
    root, _ = dataset
    travs = read_traversals(root / "traversals.json")
    pos = {f: travs[t].positions[k] for t in range(len(travs)) for k, f in enumerate(travs[t].frames)}
    train = (root / "ImageSets" / "train.txt").read_text().split()
    val = (root / "ImageSets" / "val.txt").read_text().split()
    assert train and val and not set(train) & set(val)
    assert sorted((root / "ImageSets" / "trainval.txt").read_text().split()) == sorted(travs.frames)
    a = np.array([pos[f][:2] for f in train])
    b = np.array([pos[f][:2] for f in val])
    gap = np.min(np.linalg.norm(a[:, None] - b[None], axis=2))
    assert gap > 14  # split_gap 20 m of route (a turn can shorten the straight-line distance)
    s = travs.extra["route_s"]
    assert max(s[f] for f in train) < min(s[f] for f in val)
    # Every traversal visits both regions.
    for t in travs:
        assert set(t.frames) & set(train) and set(t.frames) & set(val)


def test_deterministic_across_workers_and_resumable(dataset, tmp_path):
    root, _ = dataset
    ref = digest(root)
    other = tmp_path / "par"
    simulate(other, tiny_preset(), seed=3, workers=2, progress=False)
    assert digest(other) == ref
    # Lose some scans' files (as after a crash); a rerun writes only those, identically.
    for f in ("000002", "000007"):
        (other / "velodyne" / f"{f}.bin").unlink()
    (other / "point_labels" / "000011.bin").unlink()
    res = simulate(other, tiny_preset(), seed=3, workers=1, progress=False)
    assert res.written == 3 and res.skipped == res.frames - 3
    assert digest(other) == ref


def test_other_seed_differs_and_settings_are_checked(dataset, tmp_path):
    root, _ = dataset
    with pytest.raises(ValueError, match="already holds a dataset made with other settings"):
        simulate(root, tiny_preset(), seed=4, workers=1, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        simulate(root, tiny_preset(traversals=2), seed=3, workers=1, progress=False)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("x")
    with pytest.raises(ValueError, match="not empty"):
        simulate(junk, tiny_preset(), progress=False)
    with pytest.raises(ValueError, match="not a folder"):
        simulate(junk / "notes.txt", tiny_preset(), progress=False)
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        simulate(tmp_path / "s", tiny_preset(), seed=-1, progress=False)
    with pytest.raises(ValueError, match="unknown preset"):
        simulate(tmp_path / "s", "waymo-like", progress=False)
    res = simulate(tmp_path / "seed4", tiny_preset(traversals=1, route_length=30.0), seed=4, workers=1, progress=False)
    a = (root / "velodyne" / "000000.bin").read_bytes()
    b = (res.root / "velodyne" / "000000.bin").read_bytes()
    assert a != b


def test_cli_simulate(tmp_path, capsys):
    out = tmp_path / "cli"
    assert (
        main(
            [
                "simulate",
                "--preset",
                "kitti-like",
                "--traversals",
                "1",
                "--route-length",
                "25",
                "--out",
                str(out),
                "--no-progress",
                "--workers",
                "1",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "simulate kitti-like:" in text and "64 beams" in text and "sensor 1.73 m" in text
    assert KittiDataset(out, "trainval").frame_ids
    assert (
        main(
            [
                "simulate",
                "--preset",
                "kitti-like",
                "--traversals",
                "2",
                "--route-length",
                "25",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 2
    )
    assert "other settings" in capsys.readouterr().err


def test_dataset_statistics_measure_the_domain(dataset, tmp_path):
    from rote.data.stats import _main, aligned_iou, dataset_stats, size_shift

    root, _ = dataset
    s = dataset_stats(KittiDataset(root))
    assert s["beams"] == 40 and s["sensor_height"] == pytest.approx(2.0, abs=0.02)
    assert 0 < s["road_beams_20m"] < 40
    car = s["box_size"]["Car"]["mean"]
    assert car[0] == pytest.approx(4.7, abs=0.4) and car[1] == pytest.approx(1.9, abs=0.15)
    # Co-centred boxes: IoU = smaller volume / larger one when one holds the other.
    assert aligned_iou([3.9, 1.6, 1.56], [4.7, 1.9, 1.7])[0] == pytest.approx(3.9 * 1.6 * 1.56 / (4.7 * 1.9 * 1.7))
    assert aligned_iou([4, 2, 1], [2, 4, 1], bev=True)[0] == pytest.approx(4 / 12)
    same = size_shift([4.0, 1.8, 1.5], [[4.0, 1.8, 1.5]] * 3)
    assert same["match_3d"] == 1.0 and same["mean_iou_3d"] == pytest.approx(1.0)
    assert size_shift([3.9, 1.6, 1.56], [[4.7, 1.9, 1.7]])["match_3d"] == 0.0
    assert _main([str(root), str(root), "--plot", str(tmp_path / "sizes.png")]) == 0
    assert (tmp_path / "sizes.png").stat().st_size > 5000
