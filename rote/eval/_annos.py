"""Validation and concatenation of per-scan annotation dicts (KITTI label layout)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

# Field name -> number of columns (0: one value per box).
FIELD_COLUMNS = {
    "truncated": 0,
    "occluded": 0,
    "alpha": 0,
    "bbox": 4,
    "dimensions": 3,
    "location": 3,
    "rotation_y": 0,
    "score": 0,
    "boxes_lidar": 7,
}


class Batch:
    """Annotations of S scans concatenated: ``names`` (lower-case str array),
    one float64 array per requested field, and ``counts`` (boxes per scan)."""

    def __init__(self, names: np.ndarray, fields: dict, counts: np.ndarray):
        self.names = names
        self.fields = fields
        self.counts = counts

    def __getitem__(self, key: str) -> np.ndarray:
        return self.fields[key]

    def __len__(self) -> int:
        return len(self.names)


def check_pair(gt_annos, dt_annos) -> None:
    for what, annos in (("gt_annos", gt_annos), ("dt_annos", dt_annos)):
        if isinstance(annos, (Mapping, str, bytes, np.ndarray)) or not isinstance(annos, Sequence):
            raise ValueError(f"{what} must be a list of per-scan annotation dicts, got {type(annos).__name__}")
    if len(gt_annos) != len(dt_annos):
        raise ValueError(
            f"gt_annos and dt_annos must list the same scans: {len(gt_annos)} ground-truth scans, "
            f"{len(dt_annos)} detection scans"
        )
    if len(gt_annos) == 0:
        raise ValueError("no scans to evaluate (gt_annos is empty)")


def collect(annos, what: str, fields: Sequence[str]) -> Batch:
    """Concatenate the ``fields`` of every scan, checking presence, lengths,
    shapes and finiteness; rows named DontCare may hold any finite values."""
    names, columns, counts = [], {f: [] for f in fields}, []
    for s, anno in enumerate(annos):
        if not isinstance(anno, Mapping):
            raise ValueError(f"{what}[{s}] must be a dict of arrays, got {type(anno).__name__}")
        if "name" not in anno:
            raise ValueError(f"{what}[{s}] has no 'name' field")
        name = np.asarray(anno["name"])
        if name.ndim == 0:
            raise ValueError(f"{what}[{s}]['name'] must be a 1-D array of class names")
        if name.size and not (name.dtype.kind in "US" or all(isinstance(x, str) for x in name.ravel())):
            raise ValueError(f"{what}[{s}]['name'] must hold strings, got dtype {name.dtype}")
        n = name.shape[0]
        names.append(name.astype(str).reshape(n))
        counts.append(n)
        for f in fields:
            if f not in anno:
                raise ValueError(f"{what}[{s}] has no '{f}' field (needed for this evaluation)")
            try:
                arr = np.asarray(anno[f])
            except (TypeError, ValueError):
                raise ValueError(f"{what}[{s}]['{f}'] must hold numbers") from None
            if arr.size and arr.dtype.kind not in "fiub":  # no strings, objects or complex numbers cast quietly
                raise ValueError(f"{what}[{s}]['{f}'] must hold real numbers, got dtype {arr.dtype}")
            arr = arr.astype(np.float64)
            cols = FIELD_COLUMNS[f]
            if f == "boxes_lidar" and arr.ndim == 2 and arr.shape[1] > cols:
                arr = arr[:, :cols]  # e.g. nuScenes boxes with velocities
            if arr.size == 0 and n == 0:
                arr = arr.reshape((0, cols) if cols else (0,))
            if cols == 0 and arr.ndim == 2 and arr.shape[1] == 1:
                arr = arr[:, 0]
            expected = (n, cols) if cols else (n,)
            if arr.shape != expected:
                raise ValueError(f"{what}[{s}]['{f}'] must have shape {expected} (one row per box), got {arr.shape}")
            if not np.isfinite(arr).all():
                raise ValueError(f"{what}[{s}]['{f}'] has non-finite values (NaN or inf)")
            columns[f].append(arr)
    all_names = np.char.lower(np.concatenate(names)) if names else np.zeros(0, dtype=str)
    out = {}
    for f in fields:
        cols = FIELD_COLUMNS[f]
        out[f] = np.ascontiguousarray(np.concatenate(columns[f]) if columns[f] else np.zeros((0, cols) if cols else 0))
    batch = Batch(all_names.astype(str), out, np.asarray(counts, dtype=np.int64))
    real = batch.names != "dontcare"
    for f in ("dimensions",):
        if f in out and (out[f][real] < 0).any():
            row = int(np.flatnonzero(real & (out[f] < 0).any(axis=1))[0])
            scan = int(np.searchsorted(np.cumsum(batch.counts), row, side="right"))
            raise ValueError(
                f"{what}[{scan}]['{f}'] has a negative size (row {row - int(np.sum(batch.counts[:scan]))})"
            )
    return batch
