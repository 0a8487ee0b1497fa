"""What every importer shares: rigid-transform helpers, the class map, and
the writer of rote's layout.

An importer reads a source dataset's metadata (poses, traversal grouping,
calibration) and produces one :class:`ScanRecord` per scan; the scans'
heavy parts (points, labels) are read lazily, one scan at a time, by the
record's callables. :func:`write_layout` then writes rote's layout::

    DST/velodyne/NNNNNN.bin   linked to the source file where it already is
                              float32 x y z intensity with x forward, else
                              written (converted); --copy copies
    DST/poses/NNNNNN.txt      4x4 sensor -> world
    DST/calib/NNNNNN.txt      KITTI calibration
    DST/label_2/NNNNNN.txt    KITTI labels, names through the class map
    DST/traversals.json       one traversal per drive, frames in driving order
    DST/ImageSets/all.txt     every imported scan
    DST/import.json           what was imported, with which options

Each scan is one resumable task whose pose file is written last: a killed
import resumes where it stopped, and a bad scan never removes what is
already there. ``import.json`` is written first; an import into a folder
that holds one made with other settings is refused.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from rote.data.kitti import Calibration, Labels, write_calib, write_labels, write_pose, write_velodyne
from rote.data.traversals import Traversal, write_traversals
from rote.utils.atomic import atomic_save_npy, atomic_write_text
from rote.utils.lockfile import LOCK_NAME
from rote.utils.parallel import Task, run_batch

IMPORT_FORMAT = "rote-import/1"
NEIGHBOURS_FORMAT = "rote-neighbours/1"


class ImportDataError(ValueError):
    """Bad input: the message names the file and the problem. A ValueError,
    so the command line reports it as a clean error."""


class BadScanError(ImportDataError):
    """One scan cannot be imported (a defective point file, say); with
    ``skip_bad`` the import goes on without it."""


# --------------------------------------------------------------------------- rigid transforms


def rz(angle: float) -> np.ndarray:
    """4x4 rotation about z by `angle` radians."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def rigid(rotation, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return m


def quat_to_matrix(q) -> np.ndarray:
    """3x3 rotation of a quaternion stored w, x, y, z (as the nuScenes-style
    tables store them); it is normalised first."""
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"a rotation quaternion has 4 finite values w x y z, not all 0; got {q.tolist()}")
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def euler_xyz_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """3x3 rotation of extrinsic x-y-z Euler angles: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rzm = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rzm @ ry @ rx


def rigid_error(m) -> float:
    """How far a 4x4 matrix is from a rigid transform: the largest of
    |R^T R - I|, |det R - 1| and |last row - (0 0 0 1)|."""
    m = np.asarray(m, dtype=np.float64)
    r = m[:3, :3]
    return float(max(np.abs(r.T @ r - np.eye(3)).max(), abs(np.linalg.det(r) - 1.0), np.abs(m[3] - [0, 0, 0, 1]).max()))


def check_rigid(m, what: str, tol: float = 1e-4) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (4, 4):
        raise ImportDataError(f"{what}: expected a 4x4 matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise ImportDataError(f"{what}: the matrix has non-finite values")
    err = rigid_error(m)
    if err > tol:
        raise ImportDataError(
            f"{what}: not a rigid transform (rotation not orthonormal or last row not "
            f"0 0 0 1; error {err:.2g} > {tol:g})"
        )
    return m


def yaw_of(pose) -> float:
    """Heading of a pose's x axis in the world xy plane."""
    p = np.asarray(pose)
    return float(np.arctan2(p[1, 0], p[0, 0]))


# --------------------------------------------------------------------------- class map


class ClassMap:
    """Source category name -> KITTI class name. Keys may be glob patterns
    (``human.pedestrian.*``); the first matching key wins, ``"*"`` catches
    the rest. A value of None drops the box; a name not matched at all is
    kept as it is."""

    def __init__(self, mapping: dict, name: str = "class map"):
        if not isinstance(mapping, dict):
            raise ImportDataError(f'{name}: expected a JSON object {{"source name": "KITTI name" or null}}')
        for k, v in mapping.items():
            if not isinstance(k, str) or not (v is None or (isinstance(v, str) and v and " " not in v)):
                raise ImportDataError(
                    f"{name}: entry {k!r}: {v!r} must map a name to a class name without spaces, or to null (drop)"
                )
        self.mapping = dict(mapping)
        self.name = name

    @classmethod
    def load(cls, spec, default: dict) -> ClassMap:
        """`spec`: None (the default map), a dict, or a JSON file path."""
        if spec is None:
            return cls(default, "default class map")
        if isinstance(spec, dict):
            return cls(spec)
        path = Path(spec)
        if not path.is_file():
            raise ImportDataError(f"class map not found: {path}")
        try:
            return cls(json.loads(path.read_text()), str(path))
        except json.JSONDecodeError as exc:
            raise ImportDataError(f"{path}: not valid JSON ({exc})") from None

    def __call__(self, name: str):
        if name in self.mapping:
            return self.mapping[name]
        for k, v in self.mapping.items():
            if k != "*" and any(ch in k for ch in "*?[") and fnmatch.fnmatchcase(name, k):
                return v
        return self.mapping.get("*", name)

    def apply(self, labels: Labels) -> Labels:
        if not len(labels):
            return labels
        new = [self(str(n)) for n in labels.names]
        keep = np.array([n is not None for n in new])
        out = labels.select(keep)
        out.names = np.array([n for n in new if n is not None], dtype=object).astype(str)
        return out


# The detector classes of the paper (KITTI's Car / Pedestrian / Cyclist).
# Other road users become DontCare (ignored by the KITTI metric, not
# negatives); animals and static objects are dropped.
KITTI_NAMES = {
    "Car": "Car",
    "Van": "Car",
    "Pedestrian": "Pedestrian",
    "Person_sitting": "Pedestrian",
    "Cyclist": "Cyclist",
    "DontCare": "DontCare",
}
LYFT_CLASSES = {
    **KITTI_NAMES,
    "car": "Car",
    "pedestrian": "Pedestrian",
    "bicycle": "Cyclist",
    "motorcycle": "Cyclist",
    "truck": "DontCare",
    "bus": "DontCare",
    "other_vehicle": "DontCare",
    "emergency_vehicle": "DontCare",
    "animal": None,
}
NUSCENES_CLASSES = {
    "vehicle.car": "Car",
    "human.pedestrian.*": "Pedestrian",
    "vehicle.bicycle": "Cyclist",
    "vehicle.motorcycle": "Cyclist",
    "vehicle.*": "DontCare",
    "animal": None,
    "movable_object.*": None,
    "static_object.*": None,
}
ITHACA365_CLASSES = {
    "car": "Car",
    "pedestrian": "Pedestrian",
    "bicyclist": "Cyclist",
    "motorcyclist": "Cyclist",
    "truck": "DontCare",
    "bus": "DontCare",
}


# --------------------------------------------------------------------------- scan records


@dataclass
class ScanRecord:
    """One scan to import. `points` returns float32 (N, 4) x y z intensity in
    rote's LiDAR frame (x forward), or None when `link` names a source file
    that already is exactly that (it is then linked or copied as it is)."""

    frame_id: str
    traversal: str
    pose: np.ndarray  # (4, 4) sensor -> world
    calib: Calibration
    source: str  # the file the points come from (for messages)
    points: Callable[[], np.ndarray] | None = None
    link: str | None = None
    labels: Callable[[], Labels | None] | None = None
    ego: tuple = ()  # ego (x, y, yaw) in the world frame, for the authors' 3 m rule
    info: dict = field(default_factory=dict)  # per-scan extras (sample token, timestamp, ...)


@dataclass
class ImportResult:
    root: Path
    format: str
    frames: int  # scans in traversals.json
    traversals: int
    written: int  # scans written by this run
    resumed: int  # scans already there
    skipped: list  # (frame id, reason) of scans left out (--skip-bad)
    seconds: float
    notes: list = field(default_factory=list)
    nodes: dict = field(default_factory=dict)  # frame id -> Ray node id of the scans written on Ray


def _link_or_copy(src: Path, dst: Path, copy: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.{os.getpid()}.tmp")
    if tmp.exists() or tmp.is_symlink():
        tmp.unlink()
    if copy:
        shutil.copyfile(src, tmp)
    else:
        os.symlink(os.path.abspath(src), tmp)
    os.replace(tmp, dst)


def check_points(points, source: str, columns: int = 4) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != columns:
        raise BadScanError(f"{source}: expected ({columns}) columns per point, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise BadScanError(f"{source}: the points contain NaN or inf")
    return pts


def check_float32_file(path: Path, columns: int) -> int:
    """Number of points of a raw float32 file of `columns` columns, from its size."""
    if not path.is_file():
        raise BadScanError(f"missing point file: {path}")
    size = path.stat().st_size
    if size % (4 * columns):
        raise BadScanError(f"{path}: {size} bytes is not a whole number of points of {columns} float32 values")
    return size // (4 * columns)


def _settings_check(root: Path, manifest: dict) -> None:
    path = root / "import.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except json.JSONDecodeError:
            old = None
        if not isinstance(old, dict) or {k: old.get(k) for k in ("format", "source", "options")} != {
            k: manifest[k] for k in ("format", "source", "options")
        }:
            raise ImportDataError(
                f"{root} already holds an import made from another source or with other options "
                f"(see {path}); choose another --out or delete it"
            )
        return
    if root.exists() and any(p.name not in ("import.json", LOCK_NAME) for p in root.iterdir()):
        raise ImportDataError(f"{root} exists and is not empty (and holds no rote import); choose another --out")
    atomic_write_text(path, json.dumps(manifest, indent=1) + "\n")


def write_layout(
    out,
    fmt: str,
    source,
    options: dict,
    records: list,
    *,
    traversal_order: list | None = None,
    extras: dict | None = None,
    copy: bool = False,
    skip_bad: bool = False,
    progress: bool = True,
    workers: int | None = None,
    ppscores: Callable[[ScanRecord], Path | None] | None = None,
    ppscore_name: str = "ppscore_authors",
    notes: list | None = None,
    skipped: list = (),
    backend: str | None = None,
    backend_options: dict | None = None,
) -> ImportResult:
    """Write `records` as rote's layout under `out` (see the module docstring).

    `traversal_order`: traversal names in the order traversals.json lists
    them (default: first appearance). `extras`: more top-level fields of
    traversals.json. `ppscores(record)`: the path of an outside PP-score
    file for the scan (float32, one value per point of the raw scan), or
    None; found files are checked and stored as ``ppscore_name/``.

    The scans are written by `workers` threads of this process (``backend``
    ``"serial"`` or ``"thread"``, the default) or on a Ray cluster
    (``backend="ray"``, ``backend_options={"address": ...}``, `workers`
    None for one per CPU of the cluster), whose nodes must see `source` and
    `out` at the same paths. On Ray the labels are made here, from the
    metadata already read, and each worker reads, converts and writes (or
    links) the points and the outside PP-scores of its scans."""
    t0 = time.perf_counter()
    backend, workers = _choose_backend(backend, workers)
    root = Path(out)
    _check_records(root, source, records)
    _start_import(root, fmt, source, options, records)

    # Scans skipped as bad have no pose file, so a rerun tries them again
    # (the file may have been fixed meanwhile). `skipped`: what the importer
    # already left out while reading the metadata.
    skipped = [tuple(x) for x in skipped]
    write_scan = _scan_writer(root, copy, skip_bad, ppscores, ppscore_name)
    tasks = [Task(r.frame_id, (r,), [root / "poses" / f"{r.frame_id}.txt"]) for r in records]
    inputs = _labels_made_here(tasks, root) if backend == "ray" else ()
    res = _run_scans(write_scan, tasks, fmt, workers, backend, backend_options, progress, inputs)
    bad = _record_skipped(root, res, skipped)
    travs = _write_traversals(root, fmt, source, records, bad, traversal_order, extras)
    kept = [f for t in travs for f in t.frames]
    atomic_write_text(root / "ImageSets" / "all.txt", "".join(f"{f}\n" for f in kept))
    return ImportResult(
        root,
        fmt,
        len(kept),
        len(travs),
        len(res.ran) - sum(1 for s in res.results.values() if s.startswith("skip:")),
        len(res.skipped),
        skipped,
        time.perf_counter() - t0,
        list(notes or []),
        dict(res.nodes),
    )


def _choose_backend(backend: str | None, workers: int | None) -> tuple:
    """(backend, workers) of an import: threads of this process by default,
    one worker unless told otherwise (Ray: None, one per CPU of the cluster)."""
    if backend is None:
        backend = "serial" if workers in (None, 1) else "thread"
    if backend not in ("serial", "thread", "ray"):
        raise ImportDataError(
            f"an import runs on backend 'serial', 'thread' or 'ray', not {backend!r} (its scan "
            "readers are closures over the source's metadata, which a process pool cannot take)"
        )
    if workers is None and backend != "ray":
        workers = 1
    return backend, workers


def _check_records(root: Path, source, records: list) -> None:
    if root.exists() and not root.is_dir():
        raise ImportDataError(f"{root} exists and is not a folder; choose another --out")
    if not records:
        raise ImportDataError(f"{source}: nothing to import (no scans found)")
    ids = [r.frame_id for r in records]
    if len(set(ids)) != len(ids):
        dup = next(f for f in ids if ids.count(f) > 1)
        raise ImportDataError(f"{source}: frame id {dup} occurs twice")


def _start_import(root: Path, fmt: str, source, options: dict, records: list) -> None:
    """Create `root` and write import.json there (or check the one already there)."""
    # Through JSON and back, so that it compares equal to the manifest a resumed run reads.
    manifest = json.loads(
        json.dumps(
            {
                "format_version": IMPORT_FORMAT,
                "format": fmt,
                "source": str(Path(source).resolve()),
                "options": options,
                "frames": len(records),
            }
        )
    )
    root.mkdir(parents=True, exist_ok=True)
    _settings_check(root, manifest)


def _scan_writer(root: Path, copy: bool, skip_bad: bool, ppscores, ppscore_name: str) -> Callable:
    """The task that writes one scan: ``write_scan(record, labels_made=False,
    made=None)`` returns "ok", or "skip:REASON" for a bad scan with
    `skip_bad`. `labels_made`: the labels were made in the driver (Ray), and
    `made` holds them (or the ImportDataError that making them raised)."""

    def write_scan(rec: ScanRecord, labels_made: bool = False, made=None) -> str:
        vel = root / "velodyne" / f"{rec.frame_id}.bin"
        try:
            if rec.link is not None:
                n = check_float32_file(Path(rec.link), 4)
                _link_or_copy(Path(rec.link), vel, copy)
            else:
                pts = check_points(rec.points(), rec.source)
                n = len(pts)
                write_velodyne(vel, pts.astype(np.float32))
            if labels_made and isinstance(made, ImportDataError):
                raise made  # reading the labels failed in the driver (see _labels_made_here)
            labels = made if labels_made else (rec.labels() if rec.labels is not None else None)
            if ppscores is not None:
                src = ppscores(rec)
                if src is not None:
                    tau = _read_outside_ppscore(src, n)
                    atomic_save_npy(root / ppscore_name / f"{rec.frame_id}.npy", tau)
        except BadScanError as exc:
            if not skip_bad:
                raise
            for p in (vel,):
                if p.is_symlink() or p.exists():
                    p.unlink()
            return f"skip:{exc}"
        write_calib(root / "calib" / f"{rec.frame_id}.txt", rec.calib)
        if labels is not None:
            write_labels(root / "label_2" / f"{rec.frame_id}.txt", labels)
        # Last: the pose marks the scan as complete for a resumed run.
        write_pose(root / "poses" / f"{rec.frame_id}.txt", rec.pose)
        return "ok"

    return write_scan


def _labels_made_here(tasks: list, root: Path) -> list:
    """For Ray: make the labels of the scans still to write here and send
    them with the tasks; returns the paths every Ray worker must see."""
    # A label reader may close over every table of the source: run it
    # here and send the labels, not the tables, with each scan.
    for t in tasks:
        rec = t.args[0]
        if not t.done():
            try:
                made = rec.labels() if rec.labels is not None else None
            except ImportDataError as exc:  # raised by the scan's task, as on the local backends
                made = exc
            t.args = (replace(rec, labels=None), True, made)
    first = next((t.args[0] for t in tasks if not t.done()), None)
    return [root] + ([first.link or first.source] if first is not None else [])


def _run_scans(write_scan, tasks, fmt, workers, backend, backend_options, progress, inputs):
    """run_batch over the scans; an input error of a scan is raised again
    with how to resume."""
    try:
        return run_batch(
            write_scan,
            tasks,
            workers=workers,
            backend=backend,
            backend_options=backend_options,
            desc=f"import {fmt}",
            progress=progress,
            inputs=inputs,
        )
    except Exception as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, ImportDataError):
            n_done = sum(1 for t in tasks if t.done())
            hint = " (or --skip-bad to leave such scans out)" if isinstance(cause, BadScanError) else ""
            raise type(cause)(
                f"{cause}\n({n_done} scan(s) already imported are kept; fix the input{hint} and "
                "run the same command again to resume)"
            ) from None
        raise


def _record_skipped(root: Path, res, skipped: list) -> set:
    """Add the scans this run skipped to `skipped`, write (or remove)
    import_skipped.json, and return the ids of everything left out."""
    bad_path = root / "import_skipped.json"
    for key, status in res.results.items():
        if status.startswith("skip:"):
            skipped.append((key, status[5:]))
    if skipped:
        atomic_write_text(bad_path, json.dumps(skipped, indent=1) + "\n")
    elif bad_path.is_file():
        bad_path.unlink()
    return {f for f, _ in skipped}


def _write_traversals(root: Path, fmt: str, source, records, bad: set, traversal_order, extras) -> list:
    """traversals.json: frames in driving order, sensor positions, ego extras;
    returns the traversals written (those left with a scan)."""
    order = traversal_order or list(dict.fromkeys(r.traversal for r in records))
    by_trav = {name: [] for name in order}
    for r in records:
        if r.frame_id not in bad:
            by_trav.setdefault(r.traversal, []).append(r)
    travs, ego, info = [], [], {}
    for name, recs in by_trav.items():
        if not recs:
            continue
        travs.append(Traversal(name, [r.frame_id for r in recs], np.array([r.pose[:3, 3] for r in recs])))
        ego.append([[round(float(v), 6) for v in r.ego] for r in recs] if all(len(r.ego) for r in recs) else None)
        for r in recs:
            if r.info:
                info[r.frame_id] = r.info
    extra = {"source": {"tool": "rote import", "format": fmt, "path": str(source)}}
    if any(e is not None for e in ego):
        extra["ego"] = ego  # per traversal, per frame: ego x, y (m) and yaw (rad), world frame
    if info:
        extra["frame_info"] = info
    extra.update(extras or {})
    write_traversals(root / "traversals.json", travs, **extra)
    return travs


def write_neighbours(path, frames: dict, *, source: str, rule: str) -> Path:
    """``neighbours.json``: for each scan, the scans of each other traversal
    that a rule aggregates ({frame id: [[traversal name, [frame id, ...]],
    ...]}); ``rote ppscore --mode authors --neighbours FILE`` uses them."""
    return atomic_write_text(
        path, json.dumps({"format": NEIGHBOURS_FORMAT, "source": source, "rule": rule, "frames": frames}) + "\n"
    )


def read_neighbours(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"neighbour file not found: {path}")
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ImportDataError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != NEIGHBOURS_FORMAT or not isinstance(doc.get("frames"), dict):
        raise ImportDataError(f"{path}: not a {NEIGHBOURS_FORMAT} file")
    return doc["frames"]


def _read_outside_ppscore(path: Path, n_points: int) -> np.ndarray:
    try:
        tau = np.load(path, allow_pickle=False)
    except ValueError as exc:
        raise ImportDataError(f"{path}: not a plain .npy array ({exc})") from None
    if tau.ndim != 1 or len(tau) != n_points:
        raise ImportDataError(
            f"{path}: {tau.shape} PP-scores for a scan of {n_points} points "
            "(expected one value per point of the raw scan, in file order)"
        )
    if not np.issubdtype(tau.dtype, np.floating) or not np.isfinite(tau).all():
        raise ImportDataError(f"{path}: PP-scores must be finite floats, got dtype {tau.dtype}")
    return tau.astype(np.float32)


def format_result(res: ImportResult) -> str:
    lines = [
        f"import {res.format}: {res.frames} scans in {res.traversals} traversals -> {res.root} "
        f"({res.written} written, {res.resumed} already there) in {res.seconds:.1f} s"
    ]
    for fid, why in res.skipped[:5]:
        lines.append(f"  skipped {fid}: {why}")
    if len(res.skipped) > 5:
        lines.append(f"  ... {len(res.skipped) - 5} more skipped (see {res.root / 'import_skipped.json'})")
    lines += [f"  {n}" for n in res.notes]
    if res.nodes:
        lines.append(f"  on Ray: {len(res.nodes)} scan(s) written on {len(set(res.nodes.values()))} node(s)")
    return "\n".join(lines)


def left_out_as_too_short(where: str, n_scans: int, name: str, skip_bad: bool, skipped: list) -> bool:
    """True when a traversal of fewer than 2 scans is left out (`skip_bad`:
    recorded in `skipped` as (name, message)); an ImportDataError without
    `skip_bad`; False for a traversal that can be scored."""
    if n_scans >= 2:
        return False
    msg = f"{where}: {n_scans} scan(s); a traversal needs at least 2"
    if not skip_bad:
        raise ImportDataError(msg + " (--skip-bad leaves it out)")
    skipped.append((name, msg))
    return True
