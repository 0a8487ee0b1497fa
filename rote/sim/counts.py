"""How many distinct objects the labels of a simulated world show.

A road user is labelled in every scan that sees it (a cyclist riding ahead
of the sensor for ten scans gives ten boxes), so box counts overstate how
many objects an AP is measured on. The built-in worlds write each point's
instance id (``point_labels/``) and each scan's traversal
(``traversals.json``); an object is one instance id in one traversal (road
users are drawn anew for every traversal).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rote.data.kitti import read_calib, read_labels, read_point_labels, read_velodyne
from rote.data.traversals import read_traversals
from rote.geometry.boxes import box_point_indices


def label_instances(root, frame_id: str) -> np.ndarray:
    """The instance id of each label row of a scan: the most common instance
    id among the scan's points inside the box, 0 for a box without object
    points. int64 (L,)."""
    root = Path(root)
    return _instances(root, frame_id, read_labels(root / "label_2" / f"{frame_id}.txt"))


def _instances(root: Path, frame_id: str, labels) -> np.ndarray:
    if len(labels.names) == 0:
        return np.zeros(0, np.int64)
    boxes = labels.boxes_lidar(read_calib(root / "calib" / f"{frame_id}.txt"))
    points = read_velodyne(root / "velodyne" / f"{frame_id}.bin")
    _, instance = read_point_labels(root / "point_labels" / f"{frame_id}.bin")
    if len(instance) != len(points):
        raise ValueError(f"{frame_id}: {len(instance)} point labels for {len(points)} points")
    out = np.zeros(len(boxes), np.int64)
    for j, idx in enumerate(box_point_indices(points, boxes)):
        ids = instance[idx].astype(np.int64)
        ids = ids[ids > 0]
        if len(ids):
            out[j] = np.bincount(ids).argmax()
    return out


def count_objects(root, frame_ids, classes, depth_range=(0.0, 80.0)) -> dict:
    """Per class, ``{"boxes": n, "objects": m}`` over the labels of
    `frame_ids` whose camera-frame depth z lies in ``(lo, hi]`` (the demo's
    depth-range convention, docs/method.md §6.2). An object is a (traversal, instance
    id) pair; a box without object points counts as an object of its own."""
    root = Path(root)
    meta_path = root / "traversals.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path} not found: object counts need a simulated world (rote simulate)")
    traversal_of = read_traversals(meta_path).traversal_of
    lo, hi = depth_range
    seen = {c: set() for c in classes}
    boxes = dict.fromkeys(classes, 0)
    for fid in frame_ids:
        if fid not in traversal_of:
            raise ValueError(f"scan {fid} is in no traversal of {meta_path}")
        labels = read_labels(root / "label_2" / f"{fid}.txt")
        if len(labels.names) == 0:
            continue
        depth = np.asarray(labels.location, np.float64).reshape(-1, 3)[:, 2]
        inst = _instances(root, fid, labels)
        for j, (name, z) in enumerate(zip(labels.names, depth)):
            if name in seen and lo < z <= hi:
                boxes[name] += 1
                # Boxes without object points: one object each (keyed by the box).
                seen[name].add((traversal_of[fid], int(inst[j])) if inst[j] else (fid, -1 - j))
    return {c: {"boxes": boxes[c], "objects": len(seen[c])} for c in classes}
