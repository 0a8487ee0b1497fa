"""Detections and pseudo-labels on disk: OpenPCDet's ``result.pkl`` and ``.npz``.

The exchange format is OpenPCDet's: a list with one dict per scan,

* ``frame_id`` -- the scan (a str such as ``"000123"``, or an int);
* ``name`` -- (N,) str class names;
* ``score`` -- (N,) confidences;
* ``boxes_lidar`` -- (N, 7) LiDAR boxes ``x y z dx dy dz heading`` (z = centre);
* optionally the KITTI camera fields ``truncated``, ``occluded``, ``alpha``
  (N,), ``bbox`` (N, 4), ``dimensions`` (N, 3, l h w), ``location`` (N, 3)
  and ``rotation_y`` (N,);
* any other key (``metadata``, ``pred_labels``, ...), kept untouched.

:func:`load_detections` and :func:`save_detections` check the known fields
(shapes, lengths, finite numbers, names) and raise ValueError naming the scan
and the field. ``.pkl`` files are written with :mod:`pickle` and read with
:func:`rote.utils.safe_pickle.load_pickle`, which admits plain containers, numbers,
strings and numpy arrays only (a pickle naming anything else, which could run
code, is refused unread); ``.npz`` files hold the same content without pickle
(per-box arrays concatenated over scans plus per-scan counts), so they need
every field to be a plain numeric or string array.

Fields along the boxes (filtered together by :func:`select_boxes`): the known
per-box fields and every other array whose first dimension is the scan's
number of boxes, except the per-scan keys in :data:`SCAN_KEYS`.
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from rote.utils.safe_pickle import load_pickle

__all__ = [
    "load_detections",
    "save_detections",
    "check_detections",
    "select_boxes",
    "num_boxes",
    "frame_key",
    "empty_detection",
    "BOX_FIELDS",
    "CAMERA_FIELDS",
    "SCAN_KEYS",
]

# Known per-box fields and their trailing shapes.
BOX_FIELDS = {"name": (), "score": (), "boxes_lidar": (7,)}
CAMERA_FIELDS = {
    "truncated": (),
    "occluded": (),
    "alpha": (),
    "bbox": (4,),
    "dimensions": (3,),
    "location": (3,),
    "rotation_y": (),
}
# Keys that describe the scan, never filtered with the boxes.
SCAN_KEYS = frozenset({"frame_id", "metadata", "image_shape", "image_idx", "sample_idx", "calib", "token"})

_NPZ_FORMAT = "rote-detections/1"


# --------------------------------------------------------------------------- checks


def num_boxes(det: Mapping) -> int:
    """Number of boxes of one scan's dict (the length of its ``name``)."""
    return int(np.asarray(det["name"]).shape[0])


def frame_key(frame_id) -> str:
    """The dataset frame id of a detection's ``frame_id``: a str as is, an
    integer as six digits (``12`` -> ``"000012"``, KITTI's file names)."""
    if isinstance(frame_id, (int, np.integer)) and not isinstance(frame_id, bool):
        if frame_id < 0:
            raise ValueError(f"frame_id must be non-negative, got {frame_id}")
        return f"{int(frame_id):06d}"
    if isinstance(frame_id, bytes):
        frame_id = frame_id.decode()
    if isinstance(frame_id, (str, np.str_)) and str(frame_id):
        return str(frame_id)
    raise ValueError(f"frame_id must be a non-empty str or a non-negative int, got {frame_id!r}")


def _check_scan(det, where: str) -> dict:
    if not isinstance(det, Mapping):
        raise ValueError(f"{where}: expected a dict, got {type(det).__name__}")
    for key in ("frame_id", "name", "score", "boxes_lidar"):
        if key not in det:
            raise ValueError(
                f"{where}: missing field {key!r} (an OpenPCDet result needs frame_id, name, score, boxes_lidar)"
            )
    out = dict(det)  # unknown keys: the same objects, untouched
    try:
        frame_key(det["frame_id"])
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None
    try:
        names = np.asarray(det["name"])
    except Exception:
        raise ValueError(f"{where}: field 'name' is not an array of str") from None
    if names.ndim != 1:
        raise ValueError(f"{where}: field 'name' must be 1-D, got shape {names.shape}")
    if names.size and names.dtype.kind not in "US":
        if names.dtype == object and all(isinstance(n, str) for n in names):
            names = names.astype(str)
        else:
            raise ValueError(f"{where}: field 'name' must hold str class names, got dtype {names.dtype}")
    if names.dtype.kind == "S":
        names = names.astype(str)
    if not names.size:
        names = names.astype("<U10")
    if names.size and (np.char.str_len(names) == 0).any():
        raise ValueError(f"{where}: field 'name' has an empty class name at box {int(np.flatnonzero(names == '')[0])}")
    n = len(names)
    out["name"] = names
    for key, trail in {**BOX_FIELDS, **CAMERA_FIELDS}.items():
        if key == "name" or key not in det:
            continue
        try:
            arr = np.asarray(det[key])
        except Exception:
            raise ValueError(f"{where}: field {key!r} is not a numeric array") from None
        if arr.size == 0 and n == 0:
            arr = arr.reshape((0, *trail)) if arr.dtype.kind in "fiub" else np.zeros((0, *trail))
        if arr.dtype.kind not in "fiub":
            raise ValueError(f"{where}: field {key!r} must be numeric, got dtype {arr.dtype}")
        if arr.shape != (n, *trail):
            want = f"({n}{''.join(f', {t}' for t in trail)})"
            raise ValueError(f"{where}: field {key!r} must have shape {want} for {n} boxes, got {arr.shape}")
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            bad = int(np.flatnonzero(~np.isfinite(arr.reshape(n, -1)).all(axis=1))[0])
            raise ValueError(f"{where}: field {key!r} has non-finite values (NaN or inf), first at box {bad}")
        out[key] = arr
    sizes = out["boxes_lidar"][:, 3:6]
    if (sizes < 0).any():
        raise ValueError(
            f"{where}: boxes_lidar has a negative size at box {int(np.flatnonzero((sizes < 0).any(1))[0])}"
        )
    return out


def check_detections(detections, what: str = "detections") -> list[dict]:
    """Validate a list of per-scan detection dicts (see the module doc) and
    return shallow copies with the known fields as numpy arrays (``name`` as
    str). Duplicate frames raise ValueError."""
    if isinstance(detections, Mapping) or not isinstance(detections, Sequence) or isinstance(detections, str):
        raise ValueError(f"{what}: expected a list of per-scan dicts, got {type(detections).__name__}")
    out = []
    seen = {}
    for i, det in enumerate(detections):
        where = f"{what}: scan {i}"
        if isinstance(det, Mapping) and "frame_id" in det:
            where += f" (frame {det['frame_id']!r})"
        d = _check_scan(det, where)
        key = frame_key(d["frame_id"])
        if key in seen:
            raise ValueError(f"{what}: frame {key!r} appears twice (scans {seen[key]} and {i})")
        seen[key] = i
        out.append(d)
    return out


def empty_detection(frame_id) -> dict:
    """A scan without detections, in the OpenPCDet layout."""
    return {
        "frame_id": frame_id,
        "name": np.zeros(0, "<U10"),
        "score": np.zeros(0, np.float32),
        "boxes_lidar": np.zeros((0, 7), np.float32),
    }


def per_box_keys(det: Mapping) -> list:
    n = num_boxes(det)
    keys = []
    for key, value in det.items():
        if key in SCAN_KEYS:
            continue
        if key in BOX_FIELDS or key in CAMERA_FIELDS:
            keys.append(key)
        elif isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n:
            keys.append(key)
    return keys


def select_boxes(det: Mapping, mask) -> dict:
    """A copy of one scan's dict with only the boxes where `mask` (bool (N,)
    or indices) is set: every per-box field is indexed, per-scan fields are
    kept as they are."""
    n = num_boxes(det)
    sel = np.asarray(mask)
    if sel.dtype == bool and sel.shape != (n,):
        raise ValueError(f"mask must have shape ({n},), got {sel.shape}")
    out = dict(det)
    for key in per_box_keys(det):
        value = np.asarray(det[key])
        if value.shape[0] != n:
            value = value.reshape((n, *value.shape[1:]))
        out[key] = value[sel]
    return out


# --------------------------------------------------------------------------- files


def _kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in (".pkl", ".pickle"):
        return "pkl"
    if suffix == ".npz":
        return "npz"
    raise ValueError(f"{path}: unknown detection file type {suffix!r}; use .pkl (OpenPCDet result.pkl) or .npz")


def load_detections(path) -> list[dict]:
    """Read detections from an OpenPCDet ``result.pkl`` or a ``.npz`` written
    by :func:`save_detections`. Checks shapes and names (ValueError naming
    the scan and field); unknown keys are kept untouched.

    A ``.pkl`` is read with :func:`rote.utils.safe_pickle.load_pickle`: plain data
    only, so a pickle that would run code is a ValueError naming the file and
    what it asked for."""
    path = Path(os.fspath(path))
    kind = _kind(path)
    if not path.is_file():
        raise FileNotFoundError(f"detections file not found: {path}")
    if kind == "pkl":
        return check_detections(load_pickle(path), str(path))
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:
        raise ValueError(f"{path}: not a readable .npz ({type(exc).__name__}: {exc})") from None
    return check_detections(_from_npz(arrays, path), str(path))


def _from_npz(arrays: dict, path) -> list[dict]:
    fmt = arrays.get("__format__")
    if fmt is None or str(fmt) != _NPZ_FORMAT:
        raise ValueError(f"{path}: not a rote detections .npz (no __format__ = {_NPZ_FORMAT!r})")
    counts = arrays.get("__counts__")
    if counts is None or counts.ndim != 1 or counts.dtype.kind not in "iu" or (counts < 0).any():
        raise ValueError(f"{path}: __counts__ must be a 1-D array of non-negative whole counts")
    counts = counts.astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    scans = [{} for _ in counts]
    for key, value in arrays.items():
        if key.startswith("box/"):
            name = key[4:]
            if value.ndim == 0 or value.shape[0] != offsets[-1]:
                raise ValueError(
                    f"{path}: {key} has {value.shape[0] if value.ndim else 'no'} rows for {offsets[-1]} boxes"
                )
            for i, s in enumerate(scans):
                s[name] = value[offsets[i] : offsets[i + 1]]
        elif key.startswith("scan/"):
            name = key[5:]
            if value.ndim == 0 or value.shape[0] != len(scans):
                raise ValueError(
                    f"{path}: {key} has {value.shape[0] if value.ndim else 'no'} rows for {len(scans)} scans"
                )
            for i, s in enumerate(scans):
                v = value[i]
                s[name] = v.item() if isinstance(v, np.generic) else v
    return scans


def _to_npz(dets: list[dict], path) -> dict:
    counts = np.array([num_boxes(d) for d in dets], np.int64)
    box_keys, scan_keys = {}, {}
    for i, d in enumerate(dets):
        per_box = set(per_box_keys(d))
        for key in d:
            (box_keys if key in per_box else scan_keys).setdefault(key, []).append(i)
    out = {"__format__": np.array(_NPZ_FORMAT), "__counts__": counts}
    for key, where in box_keys.items():
        if key in scan_keys:
            raise ValueError(
                f"{path}: field {key!r} is per-box in some scans and per-scan in others; save as .pkl instead"
            )
        if len(where) != len(dets):
            raise ValueError(f"{path}: field {key!r} is missing from some scans; save as .pkl instead")
        parts = [np.asarray(d[key]) for d in dets]
        tail = {p.shape[1:] for p, d in zip(parts, dets) if num_boxes(d)}
        if len(tail) > 1:
            raise ValueError(f"{path}: field {key!r} has different shapes in different scans; save as .pkl instead")
        shape = tail.pop() if tail else parts[0].shape[1:]
        parts = [p.reshape((p.shape[0], *shape)) if p.size == 0 else p for p in parts]
        arr = np.concatenate(parts) if parts else np.zeros((0, *shape))
        if arr.dtype == object:
            raise ValueError(f"{path}: field {key!r} holds Python objects; save as .pkl instead")
        out[f"box/{key}"] = arr
    for key, where in scan_keys.items():
        if len(where) != len(dets):
            raise ValueError(f"{path}: field {key!r} is missing from some scans; save as .pkl instead")
        values = [d[key] for d in dets]
        try:
            arr = np.asarray(values)
        except Exception:
            arr = np.asarray(values, dtype=object)
        if arr.dtype == object or arr.shape[:1] != (len(dets),):
            raise ValueError(
                f"{path}: field {key!r} is not a plain number, string or array in every scan "
                "(e.g. a metadata dict); save as .pkl instead"
            )
        out[f"scan/{key}"] = arr
    return out


def save_detections(detections, path) -> Path:
    """Write detections (a list of per-scan dicts) to ``.pkl`` (OpenPCDet's
    ``result.pkl`` layout, readable by OpenPCDet's tools) or ``.npz``.
    Checked first; written atomically (a temp file renamed into place)."""
    from rote.utils.atomic import atomic_write_bytes

    path = Path(os.fspath(path))
    kind = _kind(path)
    dets = check_detections(list(detections) if not isinstance(detections, Sequence) else detections, str(path))
    if kind == "pkl":
        # Plain lists of plain dicts: readable without rote installed.
        data = pickle.dumps([dict(d) for d in dets], protocol=4)
        return atomic_write_bytes(path, data)
    buf = io.BytesIO()
    np.savez(buf, **_to_npz(dets, path))
    return atomic_write_bytes(path, buf.getvalue())
