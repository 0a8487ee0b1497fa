"""KITTI-layout readers and writers (rote.data) and KittiDataset."""

import json

import numpy as np
import pytest

from rote.data import (
    Calibration,
    KittiDataset,
    Labels,
    Traversal,
    TraversalSet,
    read_calib,
    read_labels,
    read_point_labels,
    read_pose,
    read_traversals,
    read_velodyne,
    write_calib,
    write_labels,
    write_point_labels,
    write_pose,
    write_traversals,
    write_velodyne,
)
from rote.data.kitti import MAX_POINT_DISTANCE

CANONICAL = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)


def kitti_calib(rng=None):
    """A calibration like KITTI's: canonical axes plus a small rotation."""
    rot = CANONICAL
    if rng is not None:
        a = rng.normal(0, 0.01, 3)
        rx = np.array([[1, 0, 0], [0, np.cos(a[0]), -np.sin(a[0])], [0, np.sin(a[0]), np.cos(a[0])]])
        rz = np.array([[np.cos(a[2]), -np.sin(a[2]), 0], [np.sin(a[2]), np.cos(a[2]), 0], [0, 0, 1]])
        rot = rz @ rx @ rot
    tr = np.hstack([rot, np.array([[-0.004], [-0.076], [-0.27]])])
    p2 = np.array([[721.5377, 0, 609.5593, 44.857], [0, 721.5377, 172.854, 0.2163], [0, 0, 1, 0.0027]])
    r0 = (
        np.eye(3)
        if rng is None
        else np.array([[0.9999, 0.0098, -0.0074], [-0.0099, 0.9999, -0.0043], [0.0074, 0.0044, 1.0]])
    )
    return Calibration(p2, r0, tr)


def random_boxes(rng, n):
    return np.column_stack(
        [
            rng.uniform(5, 60, n),
            rng.uniform(-20, 20, n),
            rng.uniform(-1.5, 0, n),
            rng.uniform(3, 5, n),
            rng.uniform(1.4, 2, n),
            rng.uniform(1.3, 1.9, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )


def test_velodyne_roundtrip_and_errors(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32)
    write_velodyne(tmp_path / "a.bin", pts)
    np.testing.assert_array_equal(read_velodyne(tmp_path / "a.bin"), pts)
    (tmp_path / "bad.bin").write_bytes(b"\0" * 20)
    with pytest.raises(ValueError, match="multiple of 16"):
        read_velodyne(tmp_path / "bad.bin")
    with pytest.raises(FileNotFoundError, match="velodyne"):
        read_velodyne(tmp_path / "missing.bin")
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        write_velodyne(tmp_path / "b.bin", pts[:, :3])
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_velodyne(tmp_path / "b.bin", bad)


def test_calib_roundtrip_and_errors(tmp_path):
    calib = kitti_calib(np.random.default_rng(1))
    write_calib(tmp_path / "c.txt", calib)
    text = (tmp_path / "c.txt").read_text()
    for key in ("P0:", "P1:", "P2:", "P3:", "R0_rect:", "Tr_velo_to_cam:", "Tr_imu_to_velo:"):
        assert key in text
    back = read_calib(tmp_path / "c.txt")
    np.testing.assert_allclose(back.P2, calib.P2, rtol=1e-11)
    np.testing.assert_allclose(back.R0_rect, calib.R0_rect, rtol=1e-11)
    np.testing.assert_allclose(back.Tr_velo_to_cam, calib.Tr_velo_to_cam, rtol=1e-11)
    (tmp_path / "bad.txt").write_text("P2: 1 2 3\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: " + "0 " * 12 + "\n")
    with pytest.raises(ValueError, match="P2 has 3 values"):
        read_calib(tmp_path / "bad.txt")
    (tmp_path / "nop2.txt").write_text("R0_rect: 1 0 0 0 1 0 0 0 1\n")
    with pytest.raises(ValueError, match="no P2"):
        read_calib(tmp_path / "nop2.txt")
    with pytest.raises(ValueError, match="3x4"):
        Calibration(np.eye(3), np.eye(3), np.zeros((3, 4)))


def test_projection_is_pinhole():
    calib = kitti_calib()
    p = np.array([[20.0, 3.0, -1.0]])  # LiDAR frame
    rect = calib.lidar_to_rect(p)
    np.testing.assert_allclose(rect[0], [-3.0 - 0.004, 1.0 - 0.076, 20.0 - 0.27], atol=1e-12)
    uv, depth = calib.rect_to_image(rect)
    h = calib.P2 @ np.append(rect[0], 1.0)
    np.testing.assert_allclose(uv[0], h[:2] / h[2])
    np.testing.assert_allclose(calib.rect_to_lidar(rect), p, atol=1e-12)


@pytest.mark.parametrize("perturbed", [False, True])
def test_box_conversions_roundtrip(perturbed):
    rng = np.random.default_rng(2)
    calib = kitti_calib(rng if perturbed else None)
    boxes = random_boxes(rng, 50)
    loc, dims, ry = calib.boxes_lidar_to_camera(boxes)
    np.testing.assert_allclose(dims, boxes[:, [5, 4, 3]])
    back = calib.boxes_camera_to_lidar(loc, dims, ry)
    diff = back - boxes
    diff[:, 6] = (diff[:, 6] + np.pi) % (2 * np.pi) - np.pi
    # Exact for axis-aligned calibrations; a tilted one loses only the tilt.
    np.testing.assert_allclose(diff, 0, atol=1e-9 if not perturbed else 0.05)
    if not perturbed:
        # The usual convention for KITTI's axes: ry = -heading - pi/2; location = bottom centre.
        want = (-boxes[:, 6] - np.pi / 2 + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(np.cos(ry - want), 1.0, atol=1e-12)
        np.testing.assert_allclose(loc[:, 1], -(boxes[:, 2] - boxes[:, 5] / 2) - 0.076, atol=1e-12)


def make_labels(n=3, score=False):
    rng = np.random.default_rng(3)
    return Labels(
        np.array(["Car", "Pedestrian", "Cyclist"][:n]),
        np.round(rng.uniform(0, 1, n), 2),
        rng.integers(0, 3, n),
        np.round(rng.uniform(-3, 3, n), 2),
        np.round(rng.uniform(0, 1000, (n, 4)), 2),
        np.round(rng.uniform(0.5, 4, (n, 3)), 2),
        np.round(rng.uniform(-10, 40, (n, 3)), 2),
        np.round(rng.uniform(-3, 3, n), 2),
        np.round(rng.uniform(0, 1, n), 4) if score else None,
    )


@pytest.mark.parametrize("score", [False, True])
def test_labels_roundtrip(tmp_path, score):
    labels = make_labels(score=score)
    write_labels(tmp_path / "l.txt", labels)
    lines = (tmp_path / "l.txt").read_text().splitlines()
    assert len(lines) == 3 and all(len(line.split()) == (16 if score else 15) for line in lines)
    back = read_labels(tmp_path / "l.txt")
    for f in ("truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y"):
        np.testing.assert_allclose(getattr(back, f), getattr(labels, f), atol=1e-9)
    assert list(back.names) == list(labels.names)
    assert (back.score is None) == (not score)
    write_labels(tmp_path / "empty.txt", Labels.empty())
    assert (tmp_path / "empty.txt").read_text() == ""
    assert len(read_labels(tmp_path / "empty.txt")) == 0


def test_labels_errors(tmp_path):
    (tmp_path / "a.txt").write_text("Car 0 0 0 1 2 3\n")
    with pytest.raises(ValueError, match=r"a.txt:1: a KITTI label line has 15 fields"):
        read_labels(tmp_path / "a.txt")
    (tmp_path / "b.txt").write_text("Car 0.00 0 x 1 2 3 4 1 1 1 1 1 1 0\n")
    with pytest.raises(ValueError, match="non-numeric"):
        read_labels(tmp_path / "b.txt")


def test_pose_and_point_labels_roundtrip(tmp_path):
    pose = np.eye(4)
    pose[:3, 3] = [100.5, -3.25, 1.73]
    write_pose(tmp_path / "p.txt", pose)
    np.testing.assert_array_equal(read_pose(tmp_path / "p.txt"), pose)
    (tmp_path / "p34.txt").write_text(" ".join(str(v) for v in pose[:3].ravel()))
    np.testing.assert_array_equal(read_pose(tmp_path / "p34.txt"), pose)
    (tmp_path / "bad.txt").write_text("1 2 3")
    with pytest.raises(ValueError, match="16 values"):
        read_pose(tmp_path / "bad.txt")
    cls = np.array([1, 10, 11, 12, 3], np.uint16)
    inst = np.array([0, 5, 65535, 7, 0], np.uint16)
    write_point_labels(tmp_path / "l.bin", cls, inst)
    assert (tmp_path / "l.bin").stat().st_size == 4 * 5
    c2, i2 = read_point_labels(tmp_path / "l.bin")
    np.testing.assert_array_equal(c2, cls)
    np.testing.assert_array_equal(i2, inst)
    with pytest.raises(ValueError, match="16 bits"):
        write_point_labels(tmp_path / "x.bin", np.array([1]), np.array([70000]))


def test_traversals_roundtrip_and_errors(tmp_path):
    travs = [
        Traversal("a", ["000000", "000001"], [[0, 0, 1.7], [5, 0, 1.7]]),
        Traversal("b", ["000002"], [[0.5, 0.2, 1.7]]),
    ]
    write_traversals(tmp_path / "t.json", travs, note={"k": 1})
    back = read_traversals(tmp_path / "t.json")
    assert [t.name for t in back] == ["a", "b"]
    assert back.frames == ["000000", "000001", "000002"]
    assert back.locate("000002") == (1, 0)
    assert back.extra == {"note": {"k": 1}}
    np.testing.assert_allclose(back[0].positions, [[0, 0, 1.7], [5, 0, 1.7]])
    with pytest.raises(ValueError, match="appears twice"):
        TraversalSet([Traversal("a", ["1"], [[0, 0, 0]]), Traversal("b", ["1"], [[0, 0, 0]])])
    with pytest.raises(ValueError, match="positions must be"):
        Traversal("a", ["1", "2"], [[0, 0, 0]])
    with pytest.raises(ValueError, match="in no traversal"):
        back.locate("999999")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_traversals(tmp_path / "bad.json")
    (tmp_path / "fmt.json").write_text(json.dumps({"format": "other/9", "traversals": []}))
    with pytest.raises(ValueError, match="unknown format"):
        read_traversals(tmp_path / "fmt.json")
    with pytest.raises(FileNotFoundError):
        read_traversals(tmp_path / "none.json")


def write_frame(root, fid, calib, boxes, rng):
    write_velodyne(root / "velodyne" / f"{fid}.bin", rng.normal(size=(50, 4)).astype(np.float32))
    write_calib(root / "calib" / f"{fid}.txt", calib)
    loc, dims, ry = calib.boxes_lidar_to_camera(boxes)
    n = len(boxes)
    write_labels(
        root / "label_2" / f"{fid}.txt",
        Labels(
            np.array(["Car"] * (n - 1) + ["DontCare"]),
            np.zeros(n),
            np.zeros(n, int),
            np.zeros(n),
            np.zeros((n, 4)),
            dims,
            loc,
            ry,
        ),
    )


def test_kitti_dataset_flat_layout(tmp_path):
    rng = np.random.default_rng(4)
    calib = kitti_calib()
    boxes = {}
    for i in range(3):
        fid = f"{i:06d}"
        boxes[fid] = np.round(random_boxes(rng, 3), 2)
        write_frame(tmp_path, fid, calib, boxes[fid], rng)
        write_pose(tmp_path / "poses" / f"{fid}.txt", np.eye(4))
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "train.txt").write_text("000000\n000002\n")
    ds = KittiDataset(tmp_path, "train")
    assert len(ds) == 2 and ds.frame_ids == ["000000", "000002"]
    frame = ds[1]
    assert frame.frame_id == "000002" and frame.points.shape == (50, 4)
    assert list(frame.names) == ["Car", "Car"]  # DontCare left out
    # Labels store 2 decimals: boxes come back to within rounding.
    np.testing.assert_allclose(frame.boxes[:, :6], boxes["000002"][:2, :6], atol=0.011)
    np.testing.assert_allclose(np.cos(frame.boxes[:, 6] - boxes["000002"][:2, 6]), 1, atol=1e-3)
    np.testing.assert_array_equal(frame.pose, np.eye(4))
    assert frame.point_labels is None
    assert ds["000000"].frame_id == "000000" and ds[-1].frame_id == "000002"
    with pytest.raises(IndexError, match="out of range"):
        ds[2]
    with pytest.raises(KeyError, match="not in split"):
        ds["000001"]
    assert len(KittiDataset(tmp_path)) == 3
    with pytest.raises(FileNotFoundError, match=r"split 'val' not found.*splits here: train"):
        KittiDataset(tmp_path, "val")
    (tmp_path / "calib" / "000002.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"calib/: 1 of 2 scans missing \(000002\)"):
        ds.check()
    with pytest.raises(FileNotFoundError, match="calibration file"):
        ds.calib("000002")
    with pytest.raises(FileNotFoundError, match="not a KITTI-layout dataset"):
        KittiDataset(tmp_path / "velodyne")
    with pytest.raises(FileNotFoundError, match="not found"):
        KittiDataset(tmp_path / "nowhere")


def test_kitti_dataset_official_layout(tmp_path):
    rng = np.random.default_rng(5)
    calib = kitti_calib(rng)
    write_frame(tmp_path / "training", "000000", calib, random_boxes(rng, 2), rng)
    write_velodyne(tmp_path / "testing" / "velodyne" / "000007.bin", np.zeros((3, 4), np.float32))
    write_calib(tmp_path / "testing" / "calib" / "000007.txt", calib)
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "train.txt").write_text("000000\n")
    (tmp_path / "ImageSets" / "test.txt").write_text("000007\n")
    train = KittiDataset(tmp_path, "train")
    assert train.data_dir == tmp_path / "training" and train[0].boxes.shape == (1, 7)
    test = KittiDataset(tmp_path, "test")
    frame = test[0]
    assert frame.labels is None and frame.boxes is None and frame.pose is None
    assert train.traversals is None


def _velodyne_verdict_reference(pts):
    """What read_velodyne must decide, row by row: None, or (the first bad row, why);
    a NaN or inf anywhere is reported before a point too far."""
    for i, row in enumerate(pts):
        if not np.all(np.isfinite(row)):
            return i, "NaN or inf"
    for i, row in enumerate(pts):
        if np.max(np.abs(row[:3])) > MAX_POINT_DISTANCE:
            return i, "m from the sensor"
    return None


@pytest.mark.parametrize("seed", range(40))
def test_velodyne_checks_match_a_row_by_row_reference(tmp_path, seed):
    rng = np.random.default_rng(seed)
    pts = rng.normal(scale=30.0, size=(int(rng.integers(0, 50)), 4)).astype(np.float32)
    edge = np.float32(MAX_POINT_DISTANCE)
    specials = [np.nan, np.inf, -np.inf, edge, -edge, np.nextafter(edge, np.float32(np.inf)), -2 * edge]
    for _ in range(int(rng.integers(0, 3))):  # adversarial values at random places (intensity too)
        if len(pts):
            pts[rng.integers(len(pts)), rng.integers(4)] = specials[rng.integers(len(specials))]
    path = tmp_path / "s.bin"
    path.write_bytes(pts.astype("<f4").tobytes())
    want = _velodyne_verdict_reference(pts)
    if want is None:
        np.testing.assert_array_equal(read_velodyne(path), pts)
    else:
        with pytest.raises(ValueError, match=rf"point {want[0]} .*{want[1]}"):
            read_velodyne(path)
