"""rote.sim.counts: distinct labelled objects (an object is labelled in every scan that sees it)."""

import numpy as np
import pytest

from rote.data.kitti import Labels, write_calib, write_labels, write_point_labels, write_velodyne
from rote.data.traversals import Traversal, write_traversals
from rote.sim import calibration, get_preset
from rote.sim.counts import count_objects, label_instances


def _scan(root, fid, calib, objects, rng):
    """objects: (name, lidar box, {instance: number of points inside})."""
    pts, inst = [rng.uniform([-5, -5, -1.5], [5, 5, -1.4], (50, 3))], [np.zeros(50, np.uint16)]  # ground
    for _, box, counts in objects:
        for i, n in counts.items():
            local = rng.uniform(-0.4, 0.4, (n, 3)) * box[3:6]
            pts.append(local + box[:3])
            inst.append(np.full(n, i, np.uint16))
    xyz = np.concatenate(pts)
    write_velodyne(root / "velodyne" / f"{fid}.bin", np.column_stack([xyz, np.zeros(len(xyz))]))
    write_point_labels(root / "point_labels" / f"{fid}.bin", np.zeros(len(xyz), np.uint16), np.concatenate(inst))
    write_calib(root / "calib" / f"{fid}.txt", calib)
    boxes = np.array([b for _, b, _ in objects], float).reshape(-1, 7)
    loc, dims, ry = calib.boxes_lidar_to_camera(boxes)
    k = len(boxes)
    write_labels(
        root / "label_2" / f"{fid}.txt",
        Labels(
            np.array([n for n, _, _ in objects], dtype="<U16"),
            np.zeros(k),
            np.zeros(k, int),
            np.zeros(k),
            np.zeros((k, 4)),
            dims,
            loc,
            ry,
        ),
    )


@pytest.fixture()
def world(tmp_path):
    rng = np.random.default_rng(0)
    calib = calibration(get_preset("lyft-like"))
    cyc = lambda x: np.array([x, 2.0, -0.9, 1.8, 0.6, 1.7, 0.3])  # noqa: E731
    # Traversal 0 sees cyclist 5 twice (plus a few points of instance 7 in its
    # box), a car box without object points and a pedestrian beyond 80 m;
    # traversal 1 sees instance id 5 again -- another traversal's road user.
    _scan(
        tmp_path,
        "000000",
        calib,
        [
            ("Cyclist", cyc(10.0), {5: 20, 7: 3}),
            ("Car", np.array([30.0, -4, -0.9, 4.5, 1.9, 1.7, 0]), {}),
            ("Pedestrian", np.array([95.0, 0, -0.9, 0.8, 0.7, 1.7, 0]), {9: 10}),
        ],
        rng,
    )
    _scan(tmp_path, "000001", calib, [("Cyclist", cyc(12.0), {5: 15})], rng)
    _scan(tmp_path, "000002", calib, [("Cyclist", cyc(11.0), {5: 12})], rng)
    write_traversals(
        tmp_path / "traversals.json",
        [Traversal("0", ["000000", "000001"], np.zeros((2, 3))), Traversal("1", ["000002"], np.zeros((1, 3)))],
    )
    return tmp_path


def test_label_instances_take_the_majority_and_zero_for_empty_boxes(world):
    assert label_instances(world, "000000").tolist() == [5, 0, 9]


def test_count_objects_per_traversal_and_depth_range(world):
    got = count_objects(world, ["000000", "000001", "000002"], ("Car", "Pedestrian", "Cyclist"))
    assert got == {
        "Car": {"boxes": 1, "objects": 1},
        "Pedestrian": {"boxes": 0, "objects": 0},
        "Cyclist": {"boxes": 3, "objects": 2},
    }
    wide = count_objects(world, ["000000"], ("Pedestrian",), depth_range=(0.0, 120.0))
    assert wide == {"Pedestrian": {"boxes": 1, "objects": 1}}


def test_count_objects_errors(world, tmp_path_factory):
    with pytest.raises(ValueError, match="in no traversal"):
        count_objects(world, ["000009"], ("Car",))
    with pytest.raises(FileNotFoundError, match="traversals.json"):
        count_objects(tmp_path_factory.mktemp("empty"), [], ("Car",))
