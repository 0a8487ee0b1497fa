"""Training and inference samples from a KITTI-layout dataset.

One sample (:class:`DetectionDataset`) is a scan cropped to the camera's
field of view and the config's point range, sampled to a fixed number of
points (points beyond ``far_depth`` first, as OpenPCDet does) with its
PP-scores and per-point labels carried along, and in training augmented:
ground-truth sampling from a :class:`GTDatabase`, random object scaling,
a random flip of y, a rotation about z and a global scaling. :func:`collate` stacks samples into
the batch :class:`rote.models.PointRCNN` and :class:`rote.models.PVRCNN` take.

PV-RCNN's configs describe the network only; :func:`pipeline_config` fills
in the data and training settings they leave out (:data:`VOXEL_PIPELINE`,
read from ``rote/configs/pvrcnn_pipeline.yaml``: OpenPCDet's PV-RCNN KITTI
settings, every in-range point kept).

Boxes come from ``label_2`` or, for self-training, from pseudo-labels
(``labels={frame_id: (boxes (K, 7), names (K,)[, ignored (K,) bool])}``;
ignored boxes take their points out of the point classification loss and
are no training target otherwise).
"""

from __future__ import annotations

import copy
import pickle
from pathlib import Path

import numpy as np
import torch

from rote.data import KittiDataset
from rote.data.kitti import POINT_CLASS_IDS
from rote.geometry.boxes import box_corners, box_point_indices, iou_bev, points_in_boxes
from rote.models.config import CONFIG_DIR, read_yaml
from rote.utils.atomic import atomic_write_bytes

# The pipeline settings of a config without them (PV-RCNN's): OpenPCDet's
# pv_rcnn.yaml augmentations, and no point sampling, as voxels need none.
VOXEL_PIPELINE = read_yaml(CONFIG_DIR / "pvrcnn_pipeline.yaml")
# Where collate puts the points that pad a short scan: outside every point
# range, so that the voxel detector (the only one given scans of unequal
# length) drops them.
PAD_COORDINATE = -1.0e4


def pipeline_config(config: dict) -> dict:
    """A copy of a validated detector config with every ``data`` and ``train``
    key that :class:`DetectionDataset` and the trainer read: a PointRCNN
    config has them all; a PV-RCNN config gets :data:`VOXEL_PIPELINE`'s
    (ground-truth sampling only of its own classes)."""
    cfg = copy.deepcopy(config)
    for section, defaults in VOXEL_PIPELINE.items():
        for key, value in defaults.items():
            cfg[section].setdefault(key, copy.deepcopy(value))
    if "augment" not in config["data"]:  # the defaults name all three KITTI classes
        gt = cfg["data"]["augment"]["gt_sampling"]
        for key in ("per_class", "min_points"):
            gt[key] = {c: n for c, n in gt[key].items() if c in cfg["model"]["classes"]}
    return cfg


def _rng(seed: int, epoch: int, index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(epoch), int(index)])


def front_view_mask(points: np.ndarray, calib) -> np.ndarray:
    """Points that project into the camera image (its size taken as twice
    the principal point of P2) and lie in front of it."""
    rect = calib.lidar_to_rect(points[:, :3])
    uv, depth = calib.rect_to_image(rect)
    w, h = 2 * calib.P2[0, 2], 2 * calib.P2[1, 2]
    with np.errstate(invalid="ignore"):
        return (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)


def boxes_in_view(boxes: np.ndarray, calib) -> np.ndarray:
    """(K,) bool: the boxes whose footprint, at half their height, lies
    wholly inside the camera image (:func:`front_view_mask`). The crop
    cuts the others, so their points do not show their length or width."""
    if not len(boxes):
        return np.zeros(0, bool)
    corners = box_corners(np.asarray(boxes, np.float64)[:, :7])
    mid = (corners[:, :4] + corners[:, 4:]) / 2
    return front_view_mask(mid.reshape(-1, 3), calib).reshape(len(boxes), 4).all(axis=1)


def range_mask(points: np.ndarray, rng_box) -> np.ndarray:
    lo, hi = np.asarray(rng_box[:3]), np.asarray(rng_box[3:])
    return np.all((points[:, :3] >= lo) & (points[:, :3] <= hi), axis=1)


def sample_indices(points: np.ndarray, num: int, far_depth: float, rng: np.random.Generator) -> np.ndarray:
    """``num`` indices: with more points than ``num``, every point beyond
    ``far_depth`` (if they fit) plus a random share of the near ones; with
    fewer, all points plus random repeats."""
    n = len(points)
    if n == 0:
        raise ValueError("the scan has no point left after cropping")
    if n >= num:
        depth = np.linalg.norm(points[:, :3], axis=1)
        far = np.flatnonzero(depth >= far_depth)
        near = np.flatnonzero(depth < far_depth)
        if len(far) < num:
            idx = np.concatenate([far, rng.choice(near, num - len(far), replace=False)])
        else:
            idx = rng.choice(n, num, replace=False)
    else:
        idx = np.concatenate([np.arange(n), rng.choice(n, num - n, replace=True)])
    return rng.permutation(idx)


# --------------------------------------------------------------------------- ground-truth database


class GTDatabase:
    """The points of every labelled (or pseudo-labelled) object of a set of
    scans, for ground-truth sampling. Entries: class name, box (7,), points
    (M, 4) in the LiDAR frame of their scan, PP-scores (M,) or None."""

    def __init__(self, entries: list[dict], with_ppscore: bool):
        self.entries = entries
        self.with_ppscore = with_ppscore
        self.by_class: dict = {}
        for i, e in enumerate(entries):
            self.by_class.setdefault(e["name"], []).append(i)

    def __len__(self) -> int:
        return len(self.entries)

    @classmethod
    def build(
        cls,
        dataset: KittiDataset,
        classes,
        *,
        labels=None,
        with_ppscore=False,
        frame_ids=None,
        transform=None,
        progress=True,
    ):
        """The database of the scans' (pseudo-)labels; `transform` as in
        :class:`DetectionDataset` (so that SN-resized cars are sampled)."""
        from tqdm import tqdm

        entries = []
        for fid in tqdm(
            dataset.frame_ids if frame_ids is None else frame_ids, desc="gt database", disable=not progress, unit="scan"
        ):
            boxes, names, ignored = _labels_of(dataset, fid, classes, labels)
            boxes, names = boxes[~ignored], names[~ignored]
            if not len(boxes):
                continue
            pts = dataset.points(fid)
            pps = dataset.ppscore(fid) if with_ppscore else None
            if transform is not None:
                pts, boxes = transform(pts, boxes, names, pps)
            for k, idx in enumerate(box_point_indices(pts, boxes)):
                if len(idx):
                    entries.append(
                        {
                            "name": str(names[k]),
                            "box": boxes[k].astype(np.float64),
                            "points": pts[idx].copy(),
                            "ppscore": None if pps is None else pps[idx].copy(),
                            "frame_id": fid,
                        }
                    )
        return cls(entries, with_ppscore)

    def save(self, path) -> Path:
        return atomic_write_bytes(
            path, pickle.dumps({"entries": self.entries, "with_ppscore": self.with_ppscore}, protocol=4)
        )

    @classmethod
    def load(cls, path) -> GTDatabase:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"ground-truth database not found: {path}")
        from rote.utils.safe_pickle import load_pickle

        data = load_pickle(path)  # plain data only: no code from the file runs
        if not isinstance(data, dict) or not {"entries", "with_ppscore"} <= set(data):
            raise ValueError(f"{path}: not a rote ground-truth database")
        return cls(data["entries"], data["with_ppscore"])

    def sample(self, boxes, names, points, extras, cfg, rng, frame_id):
        """Add sampled objects to a scene (in place of the scene points inside
        them). Returns boxes, names, points and the per-point extras."""
        per_class, min_points = cfg["per_class"], cfg["min_points"]
        new_boxes, new_names, new_entries = [], [], []
        existing = boxes.copy()
        for cls_name, target in per_class.items():
            want = int(target) - int(np.sum(names == cls_name))
            pool = [
                i
                for i in self.by_class.get(cls_name, [])
                if len(self.entries[i]["points"]) >= min_points.get(cls_name, 0)
                and self.entries[i]["frame_id"] != frame_id
            ]
            if want <= 0 or not pool:
                continue
            cand = [self.entries[i] for i in rng.choice(pool, min(want, len(pool)), replace=False)]
            cand_boxes = np.stack([c["box"] for c in cand])
            taken = existing if not new_boxes else np.concatenate([existing, np.stack(new_boxes)])
            for c, b in zip(cand, cand_boxes):
                if len(taken) and iou_bev(b[None], taken).max() > 0:
                    continue
                taken = np.concatenate([taken, b[None]]) if len(taken) else b[None]
                new_boxes.append(b)
                new_names.append(cls_name)
                new_entries.append(c)
        if not new_boxes:
            return boxes, names, points, extras
        nb = np.stack(new_boxes)
        keep = points_in_boxes(points, nb) < 0
        c = points.shape[1]
        points = np.concatenate([points[keep]] + [e["points"][:, :c] for e in new_entries])
        out = {}
        for key, value in extras.items():
            if value is None:
                out[key] = None
            elif key == "ppscore":
                out[key] = np.concatenate([value[keep]] + [e["ppscore"] for e in new_entries])
            else:  # per-point class ids
                out[key] = np.concatenate(
                    [value[keep]]
                    + [np.full(len(e["points"]), POINT_CLASS_IDS[e["name"]], value.dtype) for e in new_entries]
                )
        return np.concatenate([boxes, nb]), np.concatenate([names, np.array(new_names)]), points, out


def _labels_of(dataset: KittiDataset, fid, classes, labels):
    """(boxes (K, 7), names (K,), ignored (K,) bool) of a scan, of `classes` only."""
    if labels is not None:
        entry = labels.get(fid, (np.zeros((0, 7)), np.zeros(0, dtype="<U16")))
        boxes, names = np.asarray(entry[0], dtype=np.float64).reshape(-1, 7), np.asarray(entry[1]).astype(str)
        ignored = np.asarray(entry[2], bool) if len(entry) > 2 else np.zeros(len(boxes), bool)
        if len(names) != len(boxes) or len(ignored) != len(boxes):
            raise ValueError(f"pseudo-labels of scan {fid}: {len(boxes)} boxes, {len(names)} names")
    elif dataset.path("label_2", fid).is_file():
        boxes, names = dataset.boxes(fid)
        ignored = np.zeros(len(boxes), bool)
    else:
        raise FileNotFoundError(
            f"no labels for scan {fid}: {dataset.path('label_2', fid)} is missing "
            "(give pseudo-labels, or use a split with labels)"
        )
    keep = np.isin(names, list(classes))
    return boxes[keep], names[keep], ignored[keep]


# --------------------------------------------------------------------------- samples


class DetectionDataset(torch.utils.data.Dataset):
    """Samples of one split for training (``train=True``: labels required,
    augmented) or inference (deterministic sampling, no labels needed).

    `config`: a validated detector config (:func:`pipeline_config` fills in
    what a PV-RCNN config leaves out). `use_ppscore`: carry the PP-scores
    (``ppscore/NNNNNN.npy``) along so the model applies FB-S. `gt_database`:
    a :class:`GTDatabase` (training only, when the config enables
    ground-truth sampling). `transform`: an optional
    ``f(points, boxes, names, ppscore) -> (points, boxes)`` run on the raw
    scan before cropping (Statistical Normalization uses it).
    """

    def __init__(
        self,
        dataset,
        config: dict,
        *,
        split=None,
        train: bool,
        labels=None,
        use_ppscore=False,
        gt_database: GTDatabase | None = None,
        seed: int = 0,
        transform=None,
        frame_ids=None,
    ):
        self.ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset, split)
        self.cfg = pipeline_config(config)
        self.classes = list(config["model"]["classes"])
        self.train = train
        self.labels = labels
        self.use_ppscore = use_ppscore
        self.gt_database = gt_database
        self.seed = seed
        self.epoch = 0
        self.transform = transform
        self.frame_ids = list(frame_ids) if frame_ids is not None else list(self.ds.frame_ids)
        missing = [f for f in self.frame_ids if f not in self.ds]
        if missing:
            raise ValueError(f"scan {missing[0]} is not in {self.ds}")
        if use_ppscore:
            absent = [f for f in self.frame_ids if not self.ds.path("ppscore", f).is_file()]
            if absent:
                raise FileNotFoundError(
                    f"{len(absent)} of {len(self.frame_ids)} scans have no PP-scores "
                    f"(first {self.ds.path('ppscore', absent[0])}); run `rote ppscore` first"
                )
        if train and labels is None:
            self.ds.check(("velodyne", "calib", "label_2"))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __getitem__(self, i: int) -> dict:
        fid = self.frame_ids[i]
        d = self.cfg["data"]
        rng = _rng(self.seed, self.epoch if self.train else 0, i)
        raw = self.ds.points(fid)
        calib = self.ds.calib(fid)
        ppscore = self.ds.ppscore(fid) if self.use_ppscore else None
        if ppscore is not None and len(ppscore) != len(raw):
            raise ValueError(f"scan {fid}: {len(ppscore)} PP-scores for {len(raw)} points")
        plabels = (
            self.ds.point_labels(fid)[0].astype(np.int64)
            if self.ds.has("point_labels") and self.ds.path("point_labels", fid).is_file()
            else None
        )
        if self.train or self.labels is not None or self.ds.path("label_2", fid).is_file():
            boxes, names, ignored = _labels_of(self.ds, fid, self.classes, self.labels)
        else:
            boxes, names, ignored = np.zeros((0, 7)), np.zeros(0, dtype="<U16"), np.zeros(0, bool)
        if self.transform is not None:
            raw, boxes = self.transform(raw, boxes, names, ppscore)
        pts = raw if d["use_intensity"] else raw[:, :3]
        whole = boxes_in_view(boxes, calib) if d["front_view"] else np.ones(len(boxes), bool)
        keep = front_view_mask(pts, calib) if d["front_view"] else np.ones(len(pts), bool)
        pts = pts[keep]
        extras = {
            "ppscore": None if ppscore is None else ppscore[keep],
            "point_labels": None if plabels is None else plabels[keep],
        }
        if self.train:
            aug = d["augment"]
            if self.gt_database is not None and aug["gt_sampling"]["enabled"]:
                n0 = len(boxes)
                boxes, names, pts, extras = self.gt_database.sample(
                    boxes, names, pts, extras, aug["gt_sampling"], rng, fid
                )
                ignored = np.concatenate([ignored, np.zeros(len(boxes) - n0, bool)])
                whole = np.concatenate([whole, np.ones(len(boxes) - n0, bool)])  # sampled objects are whole
            pts, boxes = scale_objects(pts, boxes, aug["object_scaling"], rng)
            pts, boxes = augment(pts, boxes, aug, rng)
        keep = range_mask(pts, d["point_range"])
        pts = pts[keep]
        extras = {k: None if v is None else v[keep] for k, v in extras.items()}
        in_range = range_mask(boxes, d["point_range"]) if len(boxes) else np.zeros(0, bool)
        boxes, names, ignored, whole = boxes[in_range], names[in_range], ignored[in_range], whole[in_range]
        if d["num_points"] is None:  # every point, shuffled (voxel detectors)
            if not len(pts):
                raise ValueError(f"scan {fid} has no point left after cropping")
            idx = rng.permutation(len(pts))
        else:
            idx = sample_indices(pts, d["num_points"], d["far_depth"], rng)
        # 1-based class; negative for an ignored box (ST3D's uncertain pseudo-labels).
        cls = np.array([self.classes.index(n) + 1 for n in names], dtype=np.float64) * np.where(ignored, -1, 1)
        return {
            "frame_id": fid,
            "points": pts[idx].astype(np.float32),
            "gt_boxes": np.concatenate([boxes, cls[:, None]], axis=1).astype(np.float32)
            if len(boxes)
            else np.zeros((0, 8), np.float32),
            # 1 for a box the field-of-view crop leaves whole, 0 for one it cuts (no size loss in stage two).
            "gt_size_weight": whole.astype(np.float32),
            "ppscore": None if extras["ppscore"] is None else extras["ppscore"][idx].astype(np.float32),
            "point_labels": None if extras["point_labels"] is None else extras["point_labels"][idx],
        }


def scale_objects(points, boxes, factor_range, rng):
    """Random object scaling: each box, and the points inside it, grows or
    shrinks by its own factor drawn from ``factor_range`` (about the centre
    in x and y and the bottom face in z, so it stays on the ground). A box
    whose grown footprint would overlap another box keeps its size.

    It teaches a detector sizes beyond the source's (ST3D's random object
    scaling); off in the shipped configs, where it made the boxes noisier
    on the source (docs/experiments/2026-12-14-small-demo-runs.md)."""
    lo, hi = float(factor_range[0]), float(factor_range[1])
    if not len(boxes) or (lo == 1.0 and hi == 1.0):
        return points, boxes
    points, boxes = points.copy(), boxes.astype(np.float64).copy()
    f = rng.uniform(lo, hi, len(boxes))
    grown = boxes.copy()
    grown[:, 3:6] *= f[:, None]
    overlap = iou_bev(grown, grown) > 0
    np.fill_diagonal(overlap, False)
    f[overlap.any(axis=1) & (f > 1)] = 1.0
    owner = points_in_boxes(points, boxes)
    inside = np.flatnonzero(owner >= 0)
    k = owner[inside]
    b = boxes[k]
    bottom = b[:, 2] - b[:, 5] / 2
    points[inside, 0] = (b[:, 0] + (points[inside, 0] - b[:, 0]) * f[k]).astype(points.dtype)
    points[inside, 1] = (b[:, 1] + (points[inside, 1] - b[:, 1]) * f[k]).astype(points.dtype)
    points[inside, 2] = (bottom + (points[inside, 2] - bottom) * f[k]).astype(points.dtype)
    boxes[:, 2] = boxes[:, 2] - boxes[:, 5] / 2 + boxes[:, 5] * f / 2
    boxes[:, 3:6] *= f[:, None]
    return points, boxes


def augment(points, boxes, cfg, rng):
    """Flip y (p = 0.5), rotate about z in [-r, r], scale: OpenPCDet's world
    augmentations, applied to points and boxes together."""
    points, boxes = points.copy(), boxes.astype(np.float64).copy()
    if cfg["flip"] and rng.random() < 0.5:
        points[:, 1] = -points[:, 1]
        boxes[:, 1] = -boxes[:, 1]
        boxes[:, 6] = -boxes[:, 6]
    r = float(cfg["rotation"])
    if r > 0:
        a = rng.uniform(-r, r)
        c, s = np.cos(a), np.sin(a)
        rot = np.array([[c, -s], [s, c]])
        points[:, :2] = points[:, :2] @ rot.T
        boxes[:, :2] = boxes[:, :2] @ rot.T
        boxes[:, 6] = (boxes[:, 6] + a + np.pi) % (2 * np.pi) - np.pi
    lo, hi = cfg["scaling"]
    if hi > lo or lo != 1.0:
        f = rng.uniform(lo, hi)
        points[:, :3] *= f
        boxes[:, :6] *= f
    return points.astype(np.float32), boxes


def _pad(arrays: list[np.ndarray], length: int, value) -> np.ndarray:
    out = []
    for a in arrays:
        pad = np.full((length - len(a),) + a.shape[1:], value, a.dtype)
        out.append(np.concatenate([a, pad]) if len(pad) else a)
    return np.stack(out)


def collate(samples: list[dict]) -> dict:
    """Stack samples: points (B, N, C), gt_boxes (B, K, 8) padded with zero
    rows (class 0), gt_size_weight (B, K), ppscore (B, N) and point_labels (B, N) when every sample
    has them, frame_ids. Scans of unequal length (a PV-RCNN config keeps
    every point) are padded to the longest: points at :data:`PAD_COORDINATE`
    (zero intensity), PP-score 0, point label -1."""
    k = max(len(s["gt_boxes"]) for s in samples)
    gt = np.zeros((len(samples), max(k, 1), 8), np.float32)
    size_weight = np.ones((len(samples), max(k, 1)), np.float32)
    for i, s in enumerate(samples):
        gt[i, : len(s["gt_boxes"])] = s["gt_boxes"]
        if s.get("gt_size_weight") is not None:
            size_weight[i, : len(s["gt_boxes"])] = s["gt_size_weight"]
    n = max(len(s["points"]) for s in samples)
    pad_point = np.zeros(samples[0]["points"].shape[1], np.float32)
    pad_point[:3] = PAD_COORDINATE
    batch = {
        "frame_ids": [s["frame_id"] for s in samples],
        "points": torch.from_numpy(_pad([s["points"] for s in samples], n, pad_point)),
        "gt_boxes": torch.from_numpy(gt),
        "gt_size_weight": torch.from_numpy(size_weight),
    }
    for key, value in (("ppscore", 0.0), ("point_labels", -1)):
        if all(s[key] is not None for s in samples):
            batch[key] = torch.from_numpy(_pad([s[key] for s in samples], n, value))
    return batch


def to_device(batch: dict, device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


__all__ = [
    "DetectionDataset",
    "GTDatabase",
    "PAD_COORDINATE",
    "VOXEL_PIPELINE",
    "augment",
    "collate",
    "boxes_in_view",
    "front_view_mask",
    "pipeline_config",
    "range_mask",
    "sample_indices",
    "to_device",
]
