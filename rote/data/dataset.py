"""`KittiDataset`: scans, ground truth, calibration and poses of a dataset in
the KITTI object layout.

Two layouts are read:

* flat (what ``rote simulate`` writes, and Lyft / Ithaca365 sets converted
  to the KITTI format)::

      ROOT/velodyne/ label_2/ calib/ [poses/ point_labels/ ppscore/ traversals.json]
      ROOT/ImageSets/{train,val,trainval,...}.txt

* KITTI's own: ``ROOT/training/{velodyne,label_2,calib}``,
  ``ROOT/testing/...`` and ``ROOT/ImageSets/*.txt`` (the split ``test``
  reads ``testing/``, every other split ``training/``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rote.data.kitti import (
    Calibration,
    Labels,
    read_calib,
    read_labels,
    read_point_labels,
    read_pose,
    read_ppscore,
    read_velodyne,
)
from rote.data.traversals import TraversalSet, read_traversals


@dataclass
class Frame:
    """Everything known about one scan. Optional parts are None when the
    dataset does not have them (no labels in a test split, no poses in
    KITTI)."""

    frame_id: str
    points: np.ndarray  # (N, 4) float32 x y z intensity, LiDAR frame
    calib: Calibration
    labels: Labels | None  # raw KITTI labels (camera frame)
    boxes: np.ndarray | None  # (K, 7) LiDAR boxes of the labels (x y z dx dy dz heading, z = centre)
    names: np.ndarray | None  # (K,) class names of `boxes`
    pose: np.ndarray | None  # (4, 4) sensor-to-world
    point_labels: tuple | None  # (class_id (N,), instance_id (N,))


class KittiDataset:
    """A dataset in the KITTI layout.

    ``KittiDataset(root, split)``: `split` names ``ImageSets/<split>.txt``;
    None takes every scan in ``velodyne/``. Indexing by position or by frame
    id (``ds[0]``, ``ds["000123"]``) gives a :class:`Frame`; the ``points``,
    ``labels``, ``boxes``, ``calib``, ``pose``, ``point_labels`` and
    ``ppscore`` methods read one part only.
    """

    def __init__(self, root, split: str | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset folder not found: {self.root}")
        self.split = split
        if (self.root / "velodyne").is_dir():
            self.data_dir = self.root
        elif (self.root / "training" / "velodyne").is_dir() or (self.root / "testing" / "velodyne").is_dir():
            self.data_dir = self.root / ("testing" if split == "test" else "training")
        else:
            raise FileNotFoundError(
                f"{self.root} is not a KITTI-layout dataset: no velodyne/ folder (nor training/velodyne/)"
            )
        if split is None:
            self.frame_ids = sorted(p.stem for p in (self.data_dir / "velodyne").glob("*.bin"))
        else:
            sets = self.root / "ImageSets"
            path = sets / f"{split}.txt"
            if not path.is_file():
                have = sorted(p.stem for p in sets.glob("*.txt")) if sets.is_dir() else []
                raise FileNotFoundError(
                    f"split {split!r} not found: no {path}"
                    + (f" (splits here: {', '.join(have)})" if have else " (no ImageSets/ folder)")
                )
            self.frame_ids = _read_split(path)
        if not self.frame_ids:
            where = self.data_dir / "velodyne" if split is None else self.root / "ImageSets" / f"{split}.txt"
            raise ValueError(f"{where}: split {split!r} has no scans")
        self._index = {f: i for i, f in enumerate(self.frame_ids)}
        self._traversals = None

    # ------------------------------------------------------------------ paths
    def path(self, kind: str, frame_id) -> Path:
        ext = {
            "velodyne": ".bin",
            "point_labels": ".bin",
            "label_2": ".txt",
            "calib": ".txt",
            "poses": ".txt",
            "image_2": ".png",
        }.get(kind, ".npy")
        return self.data_dir / kind / f"{self.frame_id_of(frame_id)}{ext}"

    def frame_id_of(self, frame_id) -> str:
        """The frame id of a scan given by its id or by its index in the split."""
        if isinstance(frame_id, (int, np.integer)) and not isinstance(frame_id, bool):
            if not -len(self.frame_ids) <= frame_id < len(self.frame_ids):
                raise IndexError(f"scan index {frame_id} out of range (the split has {len(self.frame_ids)})")
            return self.frame_ids[frame_id]
        return str(frame_id)

    def has(self, kind: str) -> bool:
        """Whether the dataset has a ``kind`` folder (label_2, poses, point_labels, ppscore, ...)."""
        return (self.data_dir / kind).is_dir()

    def check(self, kinds=("velodyne", "calib", "label_2")) -> None:
        """Raise FileNotFoundError naming what is missing for the split's scans."""
        problems = []
        for kind in kinds:
            missing = [f for f in self.frame_ids if not self.path(kind, f).is_file()]
            if missing:
                head = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
                problems.append(f"{kind}/: {len(missing)} of {len(self.frame_ids)} scans missing ({head})")
        if problems:
            raise FileNotFoundError(f"{self.data_dir} is incomplete:\n  " + "\n  ".join(problems))

    # ------------------------------------------------------------------ parts
    def __len__(self) -> int:
        return len(self.frame_ids)

    def __contains__(self, frame_id) -> bool:
        return str(frame_id) in self._index

    def __iter__(self):
        for f in self.frame_ids:
            yield self[f]

    def points(self, frame_id) -> np.ndarray:
        return read_velodyne(self.path("velodyne", frame_id))

    def calib(self, frame_id) -> Calibration:
        return read_calib(self.path("calib", frame_id))

    def labels(self, frame_id) -> Labels:
        return read_labels(self.path("label_2", frame_id))

    def boxes(self, frame_id, classes=None) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth in the LiDAR frame: (boxes (K, 7), names (K,)),
        without DontCare; `classes` keeps only those names."""
        labels = self.labels(frame_id)
        keep = labels.names != "DontCare"
        if classes is not None:
            keep &= np.isin(labels.names, list(classes))
        labels = labels.select(keep)
        return labels.boxes_lidar(self.calib(frame_id)), labels.names

    def pose(self, frame_id) -> np.ndarray:
        return read_pose(self.path("poses", frame_id))

    def num_points(self, frame_id) -> int | None:
        """The scan's number of points, from the size of its velodyne file (None without one)."""
        path = self.path("velodyne", frame_id)
        return path.stat().st_size // 16 if path.is_file() else None

    def point_labels(self, frame_id) -> tuple[np.ndarray, np.ndarray]:
        path = self.path("point_labels", frame_id)
        cls, inst = read_point_labels(path)
        n = self.num_points(frame_id)
        if n is not None and len(cls) != n:
            raise ValueError(
                f"{path} has {len(cls)} labels for a scan of {n} points ({self.path('velodyne', frame_id)})"
            )
        return cls, inst

    def ppscore(self, frame_id, name: str = "ppscore") -> np.ndarray:
        """The scan's PP-scores, checked against its number of points."""
        path = self.path(name, frame_id)
        if not path.is_file():
            raise FileNotFoundError(f"missing PP-scores: {path} (run `rote ppscore {self.root}`)")
        return read_ppscore(path, self.num_points(frame_id))

    @property
    def traversals(self) -> TraversalSet | None:
        """The contents of ``traversals.json``, or None without one."""
        if self._traversals is None:
            path = self.root / "traversals.json"
            if not path.is_file():
                return None
            self._traversals = read_traversals(path)
        return self._traversals

    def __getitem__(self, key) -> Frame:
        fid = self.frame_id_of(key)
        if fid not in self._index:
            raise KeyError(f"scan {fid} is not in split {self.split!r} of {self.root}")
        points = self.points(fid)
        calib = self.calib(fid)
        labels = boxes = names = None
        if self.path("label_2", fid).is_file():
            labels = self.labels(fid)
            keep = labels.names != "DontCare"
            boxes = labels.select(keep).boxes_lidar(calib)
            names = labels.names[keep]
        pose = self.pose(fid) if self.path("poses", fid).is_file() else None
        plabels = self.point_labels(fid) if self.path("point_labels", fid).is_file() else None
        return Frame(fid, points, calib, labels, boxes, names, pose, plabels)

    def __repr__(self) -> str:
        return f"KittiDataset({str(self.root)!r}, split={self.split!r}, scans={len(self)})"


def _read_split(path: Path) -> list:
    """The frame ids of an ImageSets/*.txt file, one per line, each once."""
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    ids, seen = [], {}
    for lineno, line in enumerate(text.splitlines(), 1):
        fid = line.strip()
        if not fid:
            continue
        if fid in seen:
            raise ValueError(f"{path}:{lineno}: frame {fid!r} is listed twice (first on line {seen[fid]})")
        seen[fid] = lineno
        ids.append(fid)
    return ids
