"""Readers: KITTI ``label_2`` directories and OpenPCDet ``result.pkl`` files
become lists of per-scan annotation dicts (KITTI label layout, dimensions
reordered to l h w, as the evaluators expect).

Each dict also carries ``frame_id`` (the file stem, or the pickle's own
``frame_id``), which :func:`align` uses to pair ground truth with detections.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import numpy as np

from rote.data.kitti import label_line_error
from rote.eval._annos import FIELD_COLUMNS, collect
from rote.utils.safe_pickle import load_pickle

__all__ = [
    "read_label_file",
    "read_label_dir",
    "read_result_pkl",
    "read_split",
    "read_annos",
    "align",
    "camera_to_lidar_approx",
]


def _empty_anno(with_score: bool) -> dict:
    anno = {
        "name": np.zeros(0, dtype="<U16"),
        "truncated": np.zeros(0),
        "occluded": np.zeros(0),
        "alpha": np.zeros(0),
        "bbox": np.zeros((0, 4)),
        "dimensions": np.zeros((0, 3)),
        "location": np.zeros((0, 3)),
        "rotation_y": np.zeros(0),
    }
    if with_score:
        anno["score"] = np.zeros(0)
    return anno


def read_label_file(path) -> dict:
    """One KITTI label file: ``type truncated occluded alpha x1 y1 x2 y2 h w l
    x y z rotation_y [score]`` per line. Files with a score column (results)
    give a ``score`` field; a file mixing both raises ValueError."""
    path = os.fspath(path)
    lines = [ln.split() for ln in _read_text(path).splitlines()]
    rows = [(i + 1, ln) for i, ln in enumerate(lines) if ln]
    lengths = {len(ln) for _, ln in rows}
    if not rows:
        anno = _empty_anno(True)  # an empty result file is a scan without detections
        anno["frame_id"] = _stem(path)
        return anno
    for lineno, ln in rows:
        if len(ln) not in (15, 16):
            raise ValueError(f"{path}:{lineno}: expected 15 fields (16 with a score), got {len(ln)}")
    if len(lengths) != 1:
        raise ValueError(f"{path}: some lines have a score column and some do not")
    try:
        values = np.array([[float(v) for v in ln[1:]] for _, ln in rows], dtype=np.float64)
    except ValueError as exc:
        raise ValueError(f"{path}: non-numeric field ({exc})") from None
    for (lineno, ln), v in zip(rows, values):
        why = label_line_error(ln[0], v)
        if why:
            raise ValueError(f"{path}:{lineno}: {why}")
    anno = {
        "name": np.array([ln[0] for _, ln in rows]),
        "truncated": values[:, 0],
        "occluded": values[:, 1],
        "alpha": values[:, 2],
        "bbox": values[:, 3:7],
        "dimensions": values[:, [9, 7, 8]],  # file: h w l -> l h w
        "location": values[:, 10:13],
        "rotation_y": values[:, 13],
    }
    if values.shape[1] == 15:
        anno["score"] = values[:, 14]
    anno["frame_id"] = _stem(path)
    return anno


def _read_text(path: str) -> str:
    with open(path, "rb") as f:
        raw = f.read()
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None


def _stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def read_split(path) -> list[str]:
    """Frame ids, one per line (an ImageSets/*.txt file)."""
    ids = [ln.strip() for ln in _read_text(os.fspath(path)).splitlines() if ln.strip()]
    if not ids:
        raise ValueError(f"{path}: the split file lists no frame ids")
    return ids


def read_label_dir(directory, ids: Sequence[str] | None = None) -> list[dict]:
    """All ``*.txt`` label files of a directory (sorted by name), or those of
    ``ids`` in that order (a missing file raises FileNotFoundError)."""
    directory = os.fspath(directory)
    if not os.path.isdir(directory):
        raise FileNotFoundError(f"label directory not found: {directory}")
    if ids is None:
        ids = sorted(_stem(n) for n in os.listdir(directory) if n.endswith(".txt"))
        if not ids:
            raise ValueError(f"{directory} contains no .txt label files")
    annos = []
    for fid in ids:
        path = os.path.join(directory, f"{fid}.txt")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no label file for frame {fid!r}: {path}")
        annos.append(read_label_file(path))
    return annos


def read_result_pkl(path) -> list[dict]:
    """An OpenPCDet ``result.pkl`` (a list of per-scan dicts with the KITTI
    fields plus ``boxes_lidar`` and ``frame_id``). OpenPCDet info files
    (dicts with an ``annos`` entry) are accepted too.

    Read with :func:`rote.utils.safe_pickle.load_pickle`: plain data only, so a
    pickle that would run code is a ValueError naming the file and what it
    asked for.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"result file not found: {path}")
    data = load_pickle(path)
    if isinstance(data, Mapping) or not isinstance(data, Sequence):
        raise ValueError(f"{path}: expected a list of per-scan dicts, got {type(data).__name__}")
    annos = []
    for i, item in enumerate(data):
        if not isinstance(item, Mapping):
            raise ValueError(f"{path}: entry {i} is a {type(item).__name__}, not a dict")
        if "annos" in item and "name" not in item:  # an info dict
            anno = dict(item["annos"])
            fid = item.get("point_cloud", {}).get("lidar_idx", item.get("frame_id"))
            if fid is not None:
                anno["frame_id"] = fid
        else:
            anno = dict(item)
        if "name" not in anno:
            raise ValueError(f"{path}: entry {i} has no 'name' field")
        if "frame_id" in anno:
            anno["frame_id"] = str(anno["frame_id"])
        annos.append(anno)
    if not annos:
        raise ValueError(f"{path}: the result file lists no scans")
    # Shapes and finite values now, so that an error names the file.
    collect(annos, path, [f for f in FIELD_COLUMNS if any(f in a for a in annos)])
    return annos


def read_annos(path, ids: Sequence[str] | None = None) -> list[dict]:
    """A label directory or a ``.pkl`` file, whichever ``path`` is."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return read_label_dir(path, ids)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no such file or directory: {path}")
    annos = read_result_pkl(path)
    if ids is not None:
        by_id = _index(annos, path)
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise ValueError(f"{path} has no entry for frame {missing[0]!r} ({len(missing)} of the split missing)")
        annos = [by_id[i] for i in ids]
    return annos


def _index(annos, what) -> dict:
    by_id = {}
    for i, a in enumerate(annos):
        if "frame_id" not in a:
            raise ValueError(f"{what}: entry {i} has no frame_id, so it cannot be matched to ground truth")
        if a["frame_id"] in by_id:
            raise ValueError(f"{what}: frame {a['frame_id']!r} appears twice")
        by_id[a["frame_id"]] = a
    return by_id


def align(gt_annos, dt_annos, *, gt_name="ground truth", dt_name="detections"):
    """Pair scans by ``frame_id``: the detections' scans, in their order.
    Every detection scan must have ground truth (else ValueError)."""
    gt_by = _index(gt_annos, gt_name)
    dt_by = _index(dt_annos, dt_name)
    missing = [f for f in dt_by if f not in gt_by]
    if missing:
        raise ValueError(f"{dt_name} has frame {missing[0]!r} with no ground truth ({len(missing)} such frames)")
    ids = list(dt_by)
    return [gt_by[f] for f in ids], [dt_by[f] for f in ids]


def camera_to_lidar_approx(anno: Mapping) -> np.ndarray:
    """(N, 7) LiDAR-style boxes from camera-frame fields, with the camera as
    the sensor (x forward = camera z, y left = -camera x, z up = -camera y):
    no calibration needed, exact for distances between boxes and for ranges
    measured from the camera."""
    loc = np.asarray(anno["location"], dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(anno["dimensions"], dtype=np.float64).reshape(-1, 3)  # l h w
    ry = np.asarray(anno["rotation_y"], dtype=np.float64).reshape(-1)
    return np.column_stack(
        [loc[:, 2], -loc[:, 0], -loc[:, 1] + dims[:, 1] / 2, dims[:, 0], dims[:, 2], dims[:, 1], -ry - np.pi / 2]
    )
