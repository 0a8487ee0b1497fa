"""``nuscenes``, ``lyft``, ``ithaca365``: datasets stored as nuScenes-style
JSON tables, read with json and numpy only (no devkit needed).

Tables used: scene, sample, sample_data, ego_pose, calibrated_sensor,
sensor, log (required); sample_annotation, instance, category (for labels;
Lyft's test release lacks them, and the import then has no labels);
Ithaca365 adds ``location_token`` and ``bestpos`` to sample_data (and
``locations.json``). Quaternions are w, x, y, z; box sizes w, l, h; box
centres and rotations in the world frame.

One traversal per scene, its LIDAR_TOP keyframes in driving order (the
sample chain first_sample_token -> next), or with ``sweeps=True`` every
LIDAR_TOP sample_data of the scene (the sensor's prev/next chain). Points
are the file's first 4 columns (x y z intensity), turned into rote's
x-forward frame by K^-1 (Lyft: 180 degrees about z, nuScenes: 90 degrees,
Ithaca365: none); the pose (rote's LiDAR frame -> world) is E . C . K with
E the ego pose of that sample_data and C its calibrated sensor. Point
files are written (converted), not linked, except for Ithaca365, whose
files already are rote's format.

Labels: every annotated box of a keyframe, moved into rote's LiDAR frame
and written as KITTI labels for a virtual camera that sits at the LiDAR
and looks along x (1600 x 900 pixels, focal length 1000): the whole 360
degrees, with 2-D boxes only for those in front of the camera.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rote.data.importers.base import (
    ITHACA365_CLASSES,
    LYFT_CLASSES,
    NUSCENES_CLASSES,
    BadScanError,
    ClassMap,
    ImportDataError,
    ScanRecord,
    left_out_as_too_short,
    quat_to_matrix,
    rigid,
    rz,
    write_layout,
    yaw_of,
)
from rote.data.kitti import Calibration, Labels
from rote.geometry.boxes import box_corners
from rote.utils.lockfile import holds_folder_lock

CORE_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "log")
LABEL_TABLES = ("sample_annotation", "instance", "category")

# Native LiDAR coordinates = K . rote coordinates.
FLAVOURS = {
    "nuscenes": {"K": np.round(rz(np.pi / 2)), "columns": 5, "classes": NUSCENES_CLASSES, "labels_required": True},
    "lyft": {"K": np.round(rz(np.pi)), "columns": 5, "classes": LYFT_CLASSES, "labels_required": False},
    "ithaca365": {"K": np.eye(4), "columns": 4, "classes": ITHACA365_CLASSES, "labels_required": False},
}

IMAGE_W, IMAGE_H, FOCAL = 1600, 900, 1000.0
_LIDAR_TO_CAM = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=np.float64)  # x fwd, y left, z up -> cam


def virtual_calibration() -> Calibration:
    p2 = np.array([[FOCAL, 0, IMAGE_W / 2, 0], [0, FOCAL, IMAGE_H / 2, 0], [0, 0, 1, 0]], dtype=np.float64)
    return Calibration(p2, np.eye(3), np.hstack([_LIDAR_TO_CAM, np.zeros((3, 1))]))


class Tables:
    """The JSON tables of one folder, each as {token: record}."""

    def __init__(self, folder: Path, required, optional=()):
        self.folder = folder
        self.rows = {}
        missing = [t for t in required if not (folder / f"{t}.json").is_file()]
        if missing:
            raise ImportDataError(
                f"{folder}: missing table(s) {', '.join(f'{t}.json' for t in missing)} (needed: {', '.join(required)})"
            )
        for name in list(required) + [t for t in optional if (folder / f"{t}.json").is_file()]:
            self.rows[name] = self._load(name)

    def _load(self, name: str) -> dict:
        path = self.folder / f"{name}.json"
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ImportDataError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(data, list):
            raise ImportDataError(f"{path}: a table is a JSON list of records, got {type(data).__name__}")
        out = {}
        for i, rec in enumerate(data):
            if not isinstance(rec, dict) or not isinstance(rec.get("token"), str):
                raise ImportDataError(f"{path}: record {i} has no 'token'")
            out[rec["token"]] = rec
        return out

    def __contains__(self, name) -> bool:
        return name in self.rows

    def get(self, table: str, token, where: str) -> dict:
        try:
            return self.rows[table][token]
        except KeyError:
            raise ImportDataError(
                f"{where}: {table} token {token!r} does not resolve "
                f"({self.folder / f'{table}.json'} has no such record)"
            ) from None
        except TypeError:
            raise ImportDataError(f"{where}: a {table} token must be a string, got {token!r}") from None

    def field(self, table: str, rec: dict, name: str):
        if name not in rec:
            raise ImportDataError(f"{self.folder / f'{table}.json'}: record {rec.get('token')!r} has no field {name!r}")
        return rec[name]


def find_tables(src: Path, tables=None) -> Path:
    if tables is not None:
        t = Path(tables)
        if not (t / "scene.json").is_file():
            raise ImportDataError(f"no scene.json in {t} (--tables names the folder of the JSON tables)")
        return t
    if (src / "scene.json").is_file():
        return src
    cands = sorted(d for d in src.iterdir() if d.is_dir() and (d / "scene.json").is_file())
    if len(cands) == 1:
        return cands[0]
    if len(cands) > 1:
        raise ImportDataError(
            f"{src} holds several table folders ({', '.join(d.name for d in cands)}); choose one with --tables DIR"
        )
    raise ImportDataError(
        f"{src}: no scene.json here or in a sub-folder (e.g. v1.0-trainval/, train_data/); "
        "give the tables' folder with --tables DIR"
    )


def _bestpos(sd: dict) -> tuple:
    """(pos_type, hgt_stdev) of an Ithaca365 sample_data's bestpos, or (None, None)."""
    bp = sd.get("bestpos")
    if not isinstance(bp, dict):
        return None, None

    def pick(*path):
        flat = ".".join(path)
        if flat in bp:
            return bp[flat]
        cur = bp
        for p in path:
            if not isinstance(cur, dict) or p not in cur:
                return None
            cur = cur[p]
        return cur

    pt = pick("field", "pos_type", "type")
    hs = pick("field", "hgt_stdev")
    return (None if pt is None else int(pt)), (None if hs is None else float(hs))


def read_native_points(path: Path, columns: int, flavour: str) -> np.ndarray:
    """(N, 4) float32 x y z intensity of a native LiDAR file of `columns`
    float32 columns; a Lyft file with 4 columns (a known defect of the real
    data) is named as such."""
    if not path.is_file():
        raise BadScanError(f"missing point file: {path}")
    size = path.stat().st_size
    raw = np.fromfile(path, dtype="<f4")
    if columns == 5:
        four = size % 16 == 0
        bad = size % 20 != 0
        if not bad and four:  # both fit: the 5th column is the ring index, a small whole number
            ring = raw.reshape(-1, 5)[:, 4]
            bad = not (np.all(ring == np.round(ring)) and ring.min(initial=0) >= 0 and ring.max(initial=0) < 1024)
        if bad:
            if four and flavour == "lyft":
                raise BadScanError(
                    f"{path}: 4 columns per point instead of Lyft's 5 (x y z intensity ring): a known "
                    "defect of the Lyft release (lyft/nuscenes-devkit#50); patch the file or leave it "
                    "out with --skip-bad"
                )
            raise BadScanError(
                f"{path}: {size} bytes is not a whole number of points of 5 float32 values (x y z intensity ring)"
            )
    elif size % (4 * columns):
        raise BadScanError(f"{path}: {size} bytes is not a whole number of points of {columns} float32 values")
    pts = raw.reshape(-1, columns)[:, :4]
    if not np.isfinite(pts).all():
        raise BadScanError(f"{path}: the points contain NaN or inf")
    return np.ascontiguousarray(pts, dtype=np.float32)


def boxes_to_labels(boxes: np.ndarray, names: list, calib: Calibration) -> Labels:
    """(K, 7) rote LiDAR boxes -> KITTI labels of the virtual camera."""
    if not len(boxes):
        return Labels.empty()
    loc, dims, ry = calib.boxes_lidar_to_camera(boxes)
    alpha = (ry - np.arctan2(loc[:, 0], loc[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    bbox = np.zeros((len(boxes), 4))
    corners = box_corners(boxes)
    for i in range(len(boxes)):
        rect = calib.lidar_to_rect(corners[i])
        if rect[:, 2].min() > 0.1:
            uv, _ = calib.rect_to_image(rect)
            x1, y1 = np.maximum(uv.min(axis=0), 0)
            x2, y2 = np.minimum(uv.max(axis=0), [IMAGE_W - 1, IMAGE_H - 1])
            if x2 > x1 and y2 > y1:
                bbox[i] = [x1, y1, x2, y2]
    n = len(boxes)
    return Labels(np.array(names), np.zeros(n), np.zeros(n, int), alpha, bbox, dims, loc, ry)


def world_box_to_lidar(ann: dict, pose: np.ndarray) -> np.ndarray:
    """A sample_annotation (world frame, size w l h) as a rote LiDAR box
    (x y z dx dy dz heading, z = centre) of the scan with `pose`."""
    inv = np.linalg.inv(pose)
    c = inv[:3, :3] @ np.asarray(ann["translation"], float) + inv[:3, 3]
    r = inv[:3, :3] @ quat_to_matrix(ann["rotation"])
    w, l, h = (float(v) for v in ann["size"])
    return np.array([*c, l, w, h, np.arctan2(r[1, 0], r[0, 0])])


def _chain(tables: Tables, table: str, first: str, where: str, scene_of=None, scene=None) -> list:
    """Records of a prev/next chain from `first` (loops and strays refused)."""
    out, seen, tok = [], set(), first
    while tok:
        if tok in seen:
            raise ImportDataError(f"{where}: the {table} chain loops at token {tok!r}")
        seen.add(tok)
        rec = tables.get(table, tok, where)
        if scene_of is not None and scene_of(rec) != scene:
            break
        out.append(rec)
        tok = rec.get("next", "")
    return out


def _resolve_file(root: Path, filename: str) -> Path:
    p = root / filename
    if p.exists():
        return p
    # The Kaggle Lyft release names the folders train_lidar/, test_lidar/ ...
    parts = Path(filename).parts
    for prefix in ("train_", "test_"):
        alt = root.joinpath(prefix + parts[0], *parts[1:]) if parts else p
        if alt.exists():
            return alt
    return p


@dataclass
class _TableSource:
    """What the scan records of a table import are made from."""

    flavour: str
    src: Path  # the dataset's folder (file names are relative to it)
    folder: Path  # the folder of the JSON tables
    tb: Tables
    channel: str
    cmap: ClassMap
    have_labels: bool
    notes: list
    k: np.ndarray  # native LiDAR coordinates = K . rote coordinates
    kinv: np.ndarray
    columns: int  # float32 values per point in the native files
    calib: Calibration = field(default_factory=virtual_calibration)
    anns: dict = field(default_factory=dict)  # sample token -> its sample_annotations

    @property
    def sd_path(self) -> Path:
        return self.folder / "sample_data.json"


def _open_tables(flavour: str, src, tables, class_map, channel: str) -> _TableSource:
    """The tables of `src` (or of `tables`), checked: the core tables and,
    for labels, the annotation tables (nuScenes needs them; without them the
    other flavours import no labels, with a note)."""
    if flavour not in FLAVOURS:
        raise ImportDataError(f"unknown table flavour {flavour!r}; known: {', '.join(FLAVOURS)}")
    fl = FLAVOURS[flavour]
    src = Path(src)
    if not src.is_dir():
        raise ImportDataError(f"source folder not found: {src}")
    folder = find_tables(src, tables)
    optional = LABEL_TABLES + (("location", "locations") if flavour == "ithaca365" else ())
    tb = Tables(folder, CORE_TABLES, optional)
    have_labels = all(t in tb for t in LABEL_TABLES)
    notes = []
    if not have_labels:
        missing = [f"{t}.json" for t in LABEL_TABLES if t not in tb]
        if fl["labels_required"]:
            raise ImportDataError(f"{folder}: missing table(s) {', '.join(missing)} (nuScenes needs them for labels)")
        notes.append(f"no labels: {', '.join(missing)} not in {folder}")
    cmap = ClassMap.load(class_map, fl["classes"])
    k = fl["K"]
    return _TableSource(flavour, src, folder, tb, channel, cmap, have_labels, notes, k, np.linalg.inv(k), fl["columns"])


def _keyframes_by_sample(ts: _TableSource) -> dict:
    """sample token -> its keyframe sample_data of the source's channel."""
    tb = ts.tb
    # The channel of every sample_data, through calibrated_sensor -> sensor.
    sensor_channel = {}
    for tok, cs in tb.rows["calibrated_sensor"].items():
        sen = tb.get("sensor", tb.field("calibrated_sensor", cs, "sensor_token"), f"calibrated_sensor {tok}")
        sensor_channel[tok] = sen.get("channel")
    key_sd = {}
    for tok, sd in tb.rows["sample_data"].items():
        cs_tok = tb.field("sample_data", sd, "calibrated_sensor_token")
        if cs_tok not in sensor_channel:
            tb.get("calibrated_sensor", cs_tok, f"{ts.sd_path}: sample_data {tok}")
        if sensor_channel[cs_tok] == ts.channel and sd.get("is_key_frame", False):
            key_sd[tb.field("sample_data", sd, "sample_token")] = sd
    return key_sd


def _selected_scenes(ts: _TableSource, scenes) -> list:
    """The scene records to import, in table order (all, or those named)."""
    scene_list = list(ts.tb.rows["scene"].values())
    if scenes is not None:
        names = {s.get("name") for s in scene_list}
        missing = [s for s in scenes if s not in names]
        if missing:
            raise ImportDataError(f"scene(s) {', '.join(missing)} not in {ts.folder / 'scene.json'}")
        scene_list = [s for s in scene_list if s.get("name") in set(scenes)]
    return scene_list


def _read_scenes(ts: _TableSource, scene_list: list, key_sd: dict, sweeps: bool, skip_bad: bool, progress: bool):
    """The scan records of the scenes, one traversal per scene; returns
    (records, traversal order, skipped, sensor_to_ego)."""
    records, order, skipped = [], [], []
    sensor_to_ego = {}  # calibrated_sensor token -> C . K (rote's LiDAR frame -> ego)
    for scene in tqdm(scene_list, desc=f"{ts.flavour}: read tables", unit="scene", disable=not progress):
        name = str(scene.get("name", scene["token"]))
        where = f"{ts.folder / 'scene.json'}: scene {name}"
        sds = _scene_sample_data(ts, scene, name, where, key_sd, sweeps)
        if left_out_as_too_short(where, len(sds), name, skip_bad, skipped):
            continue
        order.append(name)
        for sd in sds:
            # Frame ids number the scans of all scenes in order.
            records.append(_scan_record(ts, sd, f"{len(records):06d}", name, sensor_to_ego))
    return records, order, skipped, sensor_to_ego


def _scene_sample_data(ts: _TableSource, scene: dict, name: str, where: str, key_sd: dict, sweeps: bool) -> list:
    """The sample_data of a scene in driving order: its keyframes (the sample
    chain), or with `sweeps` every sample_data of the sensor's chain."""
    tb = ts.tb
    samples = _chain(
        tb,
        "sample",
        tb.field("scene", scene, "first_sample_token"),
        where,
        scene_of=lambda r: r.get("scene_token"),
        scene=scene["token"],
    )
    if not samples:
        raise ImportDataError(f"{where}: no sample")
    keys = []
    for s in samples:
        if s["token"] not in key_sd:
            raise ImportDataError(
                f"{ts.folder / 'sample.json'}: sample {s['token']} of scene {name} has no "
                f"{ts.channel} keyframe in sample_data.json"
            )
        keys.append(key_sd[s["token"]])
    if not sweeps:
        return keys
    sample_scene = {t: r.get("scene_token") for t, r in tb.rows["sample"].items()}
    return _chain(
        tb,
        "sample_data",
        keys[0]["token"],
        f"{ts.sd_path}: scene {name}",
        scene_of=lambda r: sample_scene.get(r.get("sample_token")),
        scene=scene["token"],
    )


def _scan_record(ts: _TableSource, sd: dict, fid: str, name: str, sensor_to_ego: dict) -> ScanRecord:
    """The record of one sample_data: pose E . C . K, frame info, and readers
    of its points and (keyframes) labels."""
    tb = ts.tb
    tok = sd["token"]
    w = f"{ts.sd_path}: sample_data {tok}"
    ego = tb.get("ego_pose", tb.field("sample_data", sd, "ego_pose_token"), w)
    cs = tb.get("calibrated_sensor", sd["calibrated_sensor_token"], w)
    try:
        e = rigid(quat_to_matrix(ego["rotation"]), ego["translation"])
        c = rigid(quat_to_matrix(cs["rotation"]), cs["translation"])
    except (KeyError, ValueError) as exc:
        raise ImportDataError(f"{w}: bad ego_pose or calibrated_sensor ({exc})") from None
    pose = e @ c @ ts.k
    sensor_to_ego.setdefault(cs["token"], np.round(c @ ts.k, 12).tolist())
    path = _resolve_file(ts.src, tb.field("sample_data", sd, "filename"))
    is_key = bool(sd.get("is_key_frame", False))
    info = {
        "sample_data_token": tok,
        "sample_token": sd.get("sample_token", "") if is_key else "",
        "timestamp": sd.get("timestamp"),
        "keyframe": is_key,
        "calibrated_sensor": cs["token"],
    }
    if ts.flavour == "ithaca365":
        pt, hs = _bestpos(sd)
        loc = sd.get("location_token", "")
        if loc and "location" in tb:
            tb.get("location", loc, w)
        info.update(location_token=loc, pos_type=pt, hgt_stdev=hs, scene=name)
    labels = _label_reader(ts, sd.get("sample_token"), pose, w) if ts.have_labels and is_key else None
    linked = ts.columns == 4 and np.allclose(ts.k, np.eye(4))  # the file already is rote's format
    return ScanRecord(
        fid,
        name,
        pose,
        ts.calib,
        str(path),
        points=None if linked else _point_reader(path, ts.columns, ts.flavour, ts.kinv),
        link=str(path) if linked else None,
        labels=labels,
        ego=(float(e[0, 3]), float(e[1, 3]), yaw_of(e)),
        info=info,
    )


def _label_reader(ts: _TableSource, sample, pose: np.ndarray, w: str):
    """The labels of a keyframe: its sample's annotated boxes in the scan's frame."""

    def labels():
        boxes, cls = [], []
        for a in ts.anns.get(sample, []):
            inst = ts.tb.get("instance", a.get("instance_token"), f"{w}: sample_annotation {a['token']}")
            cat = ts.tb.get("category", inst.get("category_token"), f"instance {inst['token']}")
            mapped = ts.cmap(str(cat.get("name")))
            if mapped is None:
                continue
            boxes.append(world_box_to_lidar(a, pose))
            cls.append(mapped)
        return boxes_to_labels(np.array(boxes).reshape(-1, 7), cls, ts.calib)

    return labels


def _point_reader(path: Path, columns: int, flavour: str, kinv: np.ndarray):
    """The points of a native file in rote's frame. It closes over these few
    values only, not the tables: on Ray it travels to the worker."""

    def points():
        p = read_native_points(path, columns, flavour)
        p[:, :3] = p[:, :3] @ kinv[:3, :3].T.astype(np.float32)
        return p

    return points


def _ppscore_finder(pp_dir: Path):
    """The outside PP-score file of a keyframe (``<sample_token>.npy``), if any."""

    def pp_file(r: ScanRecord):
        tok = r.info.get("sample_token")
        p = pp_dir / f"{tok}.npy" if tok else None
        return p if p is not None and p.is_file() else None

    return pp_file


@holds_folder_lock("out")
def import_tables(
    flavour: str,
    src,
    out,
    *,
    tables=None,
    sweeps: bool = False,
    scenes=None,
    class_map=None,
    channel: str = "LIDAR_TOP",
    ppscores=None,
    copy: bool = False,
    skip_bad: bool = False,
    progress: bool = True,
    workers: int | None = None,
    backend: str | None = None,
    backend_options: dict | None = None,
):
    ts = _open_tables(flavour, src, tables, class_map, channel)
    pp_dir = Path(ppscores) if ppscores is not None else None
    if pp_dir is not None and not pp_dir.is_dir():
        raise ImportDataError(f"PP-score folder not found: {pp_dir}")
    key_sd = _keyframes_by_sample(ts)
    if ts.have_labels:
        for a in ts.tb.rows["sample_annotation"].values():
            ts.anns.setdefault(a.get("sample_token"), []).append(a)
    scene_list = _selected_scenes(ts, scenes)
    if flavour == "ithaca365" and "location" not in ts.tb and "locations" in ts.tb:
        ts.tb.rows["location"] = ts.tb.rows["locations"]
    records, order, skipped, sensor_to_ego = _read_scenes(ts, scene_list, key_sd, sweeps, skip_bad, progress)

    options = {
        "tables": str(ts.folder),
        "sweeps": bool(sweeps),
        "scenes": scenes,
        "channel": channel,
        "class_map": class_map if isinstance(class_map, (dict, type(None))) else str(class_map),
        "ppscores": None if pp_dir is None else str(pp_dir),
        "copy": bool(copy),
    }
    extras = {
        "frame_numbering": f"{flavour}: scenes in table order, {channel} "
        f"{'sample_data (sweeps included)' if sweeps else 'keyframes'} in driving order",
        "tables": {"flavour": flavour, "folder": str(ts.folder), "sweeps": bool(sweeps), "channel": channel},
        "sensor_to_ego": sensor_to_ego,
    }
    return write_layout(
        out,
        flavour,
        ts.src,
        options,
        records,
        traversal_order=order,
        extras=extras,
        copy=copy,
        skip_bad=skip_bad,
        progress=progress,
        workers=workers,
        backend=backend,
        backend_options=backend_options,
        ppscores=None if pp_dir is None else _ppscore_finder(pp_dir),
        notes=ts.notes,
        skipped=skipped,
    )


def import_nuscenes(src, out, **kw):
    """nuScenes (``SRC/<version>/*.json``, files relative to SRC)."""
    return import_tables("nuscenes", src, out, **kw)


def import_lyft(src, out, **kw):
    """Lyft Level 5 (tables in e.g. ``SRC/train_data``, files relative to SRC)."""
    return import_tables("lyft", src, out, **kw)


def import_ithaca365(src, out, **kw):
    """Ithaca365 (``SRC/v1.1/*.json``, files relative to SRC)."""
    return import_tables("ithaca365", src, out, **kw)
