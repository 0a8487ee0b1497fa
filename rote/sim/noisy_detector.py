"""A simulated noisy 3D detector, for tests and benchmarks of pseudo-label refinement.

It reads a scan's ground truth from a dataset written by ``rote simulate``
(labels, point labels, calibration) and produces OpenPCDet-style detections
with the errors a source-trained detector makes on a new domain:

* true objects found with a probability falling with range (and rarely when
  they have few points), their boxes jittered (centre, size, heading), a
  share of them badly localised;
* false positives on *static structures* (building facades, walls, poles,
  trees, bushes), on *persistent parked cars* (wrong-class or displaced
  boxes on cars that are there in every traversal) and on *empty road*.

Scores overlap between true and false positives (Beta distributions), so a
score threshold alone cannot separate them. Every detection carries its
kind in the extra field ``sim_kind`` (``tp``, ``tp_persistent``,
``fp_static``, ``fp_parked``, ``fp_road``) for diagnostics; ``sim_gt`` is
the index of the ground-truth box a ``tp*`` detection came from (-1
otherwise). Deterministic: the same seed and frame give the same boxes.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from rote.data.kitti import OBJECT_POINT_CLASSES, PointClass
from rote.geometry.boxes import box_corners, points_in_boxes

__all__ = ["NoisyDetector", "DEFAULT_SIZES"]

# Box sizes (dx = length, dy = width, dz = height) for false positives when
# a scan has no ground truth of the class to copy from.
DEFAULT_SIZES = {"Car": (4.5, 1.85, 1.65), "Pedestrian": (0.8, 0.75, 1.75), "Cyclist": (1.75, 0.65, 1.72)}
STATIC_CLASSES = tuple(int(c) for c in (PointClass.BUILDING, PointClass.WALL, PointClass.POLE, PointClass.VEGETATION))
ROAD_CLASS = int(PointClass.ROAD)
SIDEWALK_CLASS = int(PointClass.SIDEWALK)
OBJECT_CLASSES = OBJECT_POINT_CLASSES


@dataclass
class NoisyDetector:
    """Parameters of the simulated detector (defaults: a source model that
    finds most objects but is fooled by the new city's structures)."""

    recall: float = 0.92  # chance of finding a near object with enough points
    far_recall: float = 0.6  # ... at max_range
    max_range: float = 70.0  # no detection beyond this (BEV distance)
    min_points: int = 5  # objects with fewer points are found with chance `sparse_recall`
    sparse_recall: float = 0.3
    centre_std: float = 0.10  # metres at 0 m, growing with range
    size_std: float = 0.04  # relative
    heading_std: float = 0.04  # radians
    poor_share: float = 0.1  # badly localised true detections (4x the errors)
    fp_static: float = 5.0  # mean false positives per scan on static structures
    fp_road: float = 2.0  # ... on empty road
    fp_parked: float = 0.6  # chance of a false positive on each persistent parked car in view
    tp_score: tuple = (6.0, 2.5)  # Beta(a, b) of true-positive scores
    fp_score: tuple = (3.0, 3.0)  # Beta(a, b) of false-positive scores
    class_mix: tuple = (0.5, 0.3, 0.2)  # Car, Pedestrian, Cyclist shares of false positives
    seed: int = 0

    def __post_init__(self):
        for name in ("recall", "far_recall", "sparse_recall", "poor_share", "fp_parked"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        for name in ("max_range", "centre_std", "size_std", "heading_std", "fp_static", "fp_road"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if len(self.class_mix) != 3 or min(self.class_mix) < 0 or sum(self.class_mix) <= 0:
            raise ValueError("class_mix must be three non-negative shares (Car, Pedestrian, Cyclist)")

    # ------------------------------------------------------------------ one scan
    def detect(self, ds, frame_id) -> dict:
        """Detections for one scan of `ds` (a :class:`rote.data.KittiDataset`
        with ``label_2``, ``calib`` and ``point_labels``)."""
        fid = ds.frame_id_of(frame_id)
        rng = np.random.default_rng(np.random.SeedSequence([int(self.seed), zlib.crc32(fid.encode())]))
        scan = _read_scan(ds, fid, self.max_range)
        found = _Detections()
        # The random draws come in this order: true objects, static structures, road.
        self._true_objects(rng, scan, found)
        self._static_false_positives(rng, scan, found)
        self._road_false_positives(rng, scan, found)
        return found.as_openpcdet(fid, scan)

    def _true_objects(self, rng, scan: _Scan, found: _Detections) -> None:
        """Each ground-truth object found with a chance falling with range (and
        with few points), its box jittered; persistent parked cars may bring a
        false positive of their own."""
        gt, pts = scan.gt, scan.pts
        owner = points_in_boxes(pts, gt) if len(gt) else np.full(len(pts), -1, np.int32)
        npts = np.bincount(owner[owner >= 0], minlength=len(gt))
        for j, (box, name) in enumerate(zip(gt, scan.gt_names)):
            r = float(np.hypot(box[0], box[1]))
            if r > self.max_range:
                continue
            p = self.recall + (self.far_recall - self.recall) * min(r / self.max_range, 1.0)
            if npts[j] < self.min_points:
                p = min(p, self.sparse_recall)
            if rng.random() >= p:
                continue
            mine = owner == j
            is_persistent = (
                bool(len(scan.persistent))
                and name == "Car"
                and mine.any()
                and np.mean(np.isin(scan.inst[mine], scan.persistent) & (scan.cls[mine] == 10)) > 0.5
            )
            scale = 4.0 if rng.random() < self.poor_share else 1.0
            b = box.copy()
            b[:2] += rng.normal(0, self.centre_std * (1 + r / 30) * scale, 2)
            b[2] += rng.normal(0, 0.05 * scale)
            b[3:6] *= np.exp(rng.normal(0, self.size_std * scale, 3))
            b[6] += rng.normal(0, self.heading_std * scale)
            found.add(b, str(name), rng.beta(*self.tp_score), "tp_persistent" if is_persistent else "tp", j)
            if is_persistent and rng.random() < self.fp_parked:
                fp, cname = _parked_false_positive(rng, box, scan)
                found.add(fp, cname, rng.beta(*self.fp_score), "fp_parked")

    def _static_false_positives(self, rng, scan: _Scan, found: _Detections) -> None:
        """Boxes of any class on points of buildings, walls, poles and vegetation in view."""
        pts, cls = scan.pts, scan.cls
        static = np.flatnonzero(scan.in_view & np.isin(cls, STATIC_CLASSES))
        for _ in range(rng.poisson(self.fp_static) if len(static) else 0):
            q = pts[static[rng.integers(len(static))]]
            cname = _pick_class(rng, self.class_mix)
            size = _size(scan.gt, scan.gt_names, cname)
            heading = rng.uniform(-np.pi, np.pi)
            g = _ground_z(pts, cls, near=q[:2], default=scan.ground)
            box = np.array([q[0], q[1], g + size[2] / 2, *size, heading])
            found.add(box, cname, rng.beta(*self.fp_score), "fp_static")

    def _road_false_positives(self, rng, scan: _Scan, found: _Detections) -> None:
        """Car boxes on road points in view, away from every object."""
        pts, cls, gt = scan.pts, scan.cls, scan.gt
        centres = gt[:, :2] if len(gt) else np.zeros((0, 2))
        road = np.flatnonzero(scan.in_view & (cls == ROAD_CLASS))
        if len(road) and len(centres):
            far = np.min(np.hypot(pts[road, 0:1] - centres[:, 0], pts[road, 1:2] - centres[:, 1]), axis=1) > 5.0
            road = road[far]
        objects = pts[np.isin(cls, OBJECT_CLASSES)]
        for _ in range(rng.poisson(self.fp_road) if len(road) else 0):
            q = pts[road[rng.integers(len(road))]]
            if len(objects) and np.min(np.hypot(objects[:, 0] - q[0], objects[:, 1] - q[1])) < 3.0:
                continue
            size = _size(gt, scan.gt_names, "Car")
            heading = rng.uniform(-np.pi, np.pi)
            box = np.array([q[0], q[1], q[2] + size[2] / 2, *size, heading])
            found.add(box, "Car", rng.beta(*self.fp_score), "fp_road")

    def detect_all(self, ds, frame_ids=None, *, progress: bool = False) -> list:
        """Detections for `frame_ids` (default: every scan of `ds`)."""
        from tqdm import tqdm

        ids = ds.frame_ids if frame_ids is None else list(frame_ids)
        return [self.detect(ds, f) for f in tqdm(ids, desc="noisy detector", unit="scan", disable=not progress)]


# --------------------------------------------------------------------------- helpers


@dataclass
class _Scan:
    """What the detector reads of one scan: points, their labels, the ground truth."""

    pts: np.ndarray  # (N, 3) x, y, z
    cls: np.ndarray  # point class of each point
    inst: np.ndarray  # instance id of each point
    calib: object
    gt: np.ndarray  # (M, 7) ground-truth boxes of Car, Pedestrian, Cyclist
    gt_names: np.ndarray
    persistent: np.ndarray  # instance ids of the parked cars there in every traversal
    width: float  # image size
    height: float
    in_view: np.ndarray  # points in the camera image and within max_range
    ground: float  # height of the road


def _read_scan(ds, fid: str, max_range: float) -> _Scan:
    pts = ds.points(fid)[:, :3]
    cls, inst = ds.point_labels(fid)
    if len(cls) != len(pts):
        raise ValueError(f"{ds.path('point_labels', fid)}: {len(cls)} labels for {len(pts)} points")
    calib = ds.calib(fid)
    gt, gt_names = ds.boxes(fid, classes=("Car", "Pedestrian", "Cyclist"))
    persistent = _persistent_ids(ds)
    width, height = _image_size(ds)
    in_view = _in_view(pts, calib, width, height) & (np.hypot(pts[:, 0], pts[:, 1]) < max_range)
    ground = _ground_z(pts, cls)
    return _Scan(pts, cls, inst, calib, gt, gt_names, persistent, width, height, in_view, ground)


class _Detections:
    """Detections as they are made, one list per field."""

    def __init__(self):
        self.rows, self.names, self.scores, self.kinds, self.src = [], [], [], [], []

    def add(self, box, name: str, score: float, kind: str, gt: int = -1) -> None:
        self.rows.append(box)
        self.names.append(name)
        self.scores.append(score)
        self.kinds.append(kind)
        self.src.append(gt)

    def as_openpcdet(self, fid: str, scan: _Scan) -> dict:
        """The detections as OpenPCDet emits them, by descending score, with
        the camera fields and the simulator's sim_kind and sim_gt."""
        boxes = np.array(self.rows, np.float64).reshape(-1, 7)
        boxes[:, 6] = (boxes[:, 6] + np.pi) % (2 * np.pi) - np.pi
        scores = np.array(self.scores, np.float64)
        order = np.argsort(-scores, kind="stable")  # detectors emit boxes by descending score
        boxes, scores = boxes[order], scores[order]
        names = np.array(self.names, dtype="<U10")[order] if self.names else np.zeros(0, "<U10")
        kinds = np.array(self.kinds, dtype="<U13")[order] if self.kinds else np.zeros(0, "<U13")
        src = np.array(self.src, np.int64)[order] if self.src else np.zeros(0, np.int64)
        det = {
            "frame_id": fid,
            "name": names,
            "score": scores.astype(np.float32),
            "boxes_lidar": boxes.astype(np.float32),
        }
        det.update(_camera_fields(boxes, scan.calib, scan.width, scan.height))
        det["sim_kind"] = kinds
        det["sim_gt"] = src
        return det


def _parked_false_positive(rng, box: np.ndarray, scan: _Scan) -> tuple:
    """(box, class) of a false positive on a persistent parked car: a
    pedestrian or cyclist at its side, or a car box displaced along it."""
    fp = box.copy()
    if rng.random() < 0.5:  # a pedestrian or cyclist "seen" on the parked car's side
        cname = "Pedestrian" if rng.random() < 0.6 else "Cyclist"
        size = _size(scan.gt, scan.gt_names, cname)
        off = rng.uniform(-0.4, 0.4) * box[3]
        c, s = np.cos(box[6]), np.sin(box[6])
        heading = rng.uniform(-np.pi, np.pi)
        fp = np.array([box[0] + c * off, box[1] + s * off, scan.ground + size[2] / 2, *size, heading])
    else:  # a car box displaced along the parked car by half its length
        cname = "Car"
        off = rng.choice([-1, 1]) * rng.uniform(0.45, 0.7) * box[3]
        fp[0] += np.cos(box[6]) * off
        fp[1] += np.sin(box[6]) * off
    return fp, cname


def _persistent_ids(ds) -> np.ndarray:
    travs = ds.traversals
    if travs is None:
        return np.zeros(0, np.uint32)
    return np.array(travs.extra.get("persistent_instances", []), np.uint32)


def _image_size(ds) -> tuple:
    travs = ds.traversals
    cam = {}
    if travs is not None:
        cam = travs.extra.get("generator", {}).get("settings", {}).get("camera", {})
    return float(cam.get("width", 1242)), float(cam.get("height", 375))


def _in_view(pts, calib, width, height) -> np.ndarray:
    rect = calib.lidar_to_rect(pts)
    ok = rect[:, 2] > 0.5
    uv, _ = calib.rect_to_image(rect)
    with np.errstate(invalid="ignore"):
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
    return ok


def _ground_z(pts, cls, near=None, default=None) -> float:
    road = (cls == ROAD_CLASS) | (cls == SIDEWALK_CLASS)
    if near is not None:
        road &= np.hypot(pts[:, 0] - near[0], pts[:, 1] - near[1]) < 8.0
    if road.sum() >= 5:
        return float(np.median(pts[road, 2]))
    if default is not None:
        return default
    return float(np.percentile(pts[:, 2], 5)) if len(pts) else 0.0


def _size(gt, gt_names, cname) -> np.ndarray:
    sel = gt_names == cname
    if sel.any():
        return gt[sel, 3:6].mean(axis=0)
    return np.array(DEFAULT_SIZES[cname], np.float64)


def _pick_class(rng, mix) -> str:
    p = np.asarray(mix, np.float64)
    return ("Car", "Pedestrian", "Cyclist")[int(rng.choice(3, p=p / p.sum()))]


def _camera_fields(boxes, calib, width, height) -> dict:
    n = len(boxes)
    if not n:
        return {
            "truncated": np.zeros(0),
            "occluded": np.zeros(0),
            "alpha": np.zeros(0),
            "bbox": np.zeros((0, 4)),
            "dimensions": np.zeros((0, 3)),
            "location": np.zeros((0, 3)),
            "rotation_y": np.zeros(0),
        }
    loc, dims_hwl, ry = calib.boxes_lidar_to_camera(boxes)
    alpha = (ry - np.arctan2(loc[:, 0], loc[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    bbox = np.zeros((n, 4))
    for i, b in enumerate(boxes):
        corners = box_corners(b[None])[0]
        rect = calib.lidar_to_rect(corners)
        rect[:, 2] = np.maximum(rect[:, 2], 0.1)
        uv, _ = calib.rect_to_image(rect)
        x1, y1 = uv.min(axis=0)
        x2, y2 = uv.max(axis=0)
        bbox[i] = [
            np.clip(x1, 0, width - 1),
            np.clip(y1, 0, height - 1),
            np.clip(x2, 0, width - 1),
            np.clip(y2, 0, height - 1),
        ]
    return {
        "truncated": np.zeros(n),
        "occluded": np.zeros(n),
        "alpha": alpha,
        "bbox": bbox,
        "dimensions": dims_hwl[:, [2, 0, 1]],
        "location": loc,
        "rotation_y": ry,
    }
