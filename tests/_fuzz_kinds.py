"""The kinds of file rote reads, for the fuzz test (tests/test_fuzz_files.py):
for each, valid files to start from, rote's reader, a strict reference
parser (tests/_fuzz.py explains the verdicts) and mutations of its own.

The references are written from the formats (rote/data/kitti.py,
rote/data/traversals.py, rote/data/detections.py, rote/eval/annotations.py, the shipped configs,
rote's checkpoint layout), not from the readers.
"""

from __future__ import annotations

import io
import json
import math
import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np
from _fuzz import Invalid, Kind, Maybe, Valid

FID = "000000"
N_POINTS = 40
POINT_CLASS_IDS = {0, 1, 2, 3, 4, 5, 6, 7, 10, 11, 12}  # rote/data/kitti.py, POINT_CLASSES
MAX_POINT_DISTANCE = 1e4  # metres: no LiDAR return is farther (rote/data/kitti.py)
ROTATION_TOLERANCE = 1e-3  # |R^T R - I| allowed in a stored rotation


def _rot(axis, angle):
    c, s = math.cos(angle), math.sin(angle)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    m = np.eye(3)
    m[i, i] = m[j, j] = c
    m[i, j], m[j, i] = -s, s
    return m


# --------------------------------------------------------------------------- the dataset


def make_dataset(folder: Path) -> Path:
    """A one-scan KITTI-layout dataset with every file rote reads for a scan."""
    from rote.data import (
        Calibration,
        Labels,
        Traversal,
        write_calib,
        write_labels,
        write_point_labels,
        write_pose,
        write_traversals,
        write_velodyne,
    )

    root = folder / "ds"
    rng = np.random.default_rng(7)
    pts = rng.uniform([-30, -30, -2, 0], [30, 30, 2, 1], (N_POINTS, 4)).astype(np.float32)
    write_velodyne(root / "velodyne" / f"{FID}.bin", pts)
    cls = rng.choice([0, 1, 3, 10, 11], N_POINTS).astype(np.uint16)
    write_point_labels(root / "point_labels" / f"{FID}.bin", cls, np.where(cls >= 10, 3, 0).astype(np.uint16))
    lidar_to_cam = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    tr = np.hstack([_rot(1, 0.01) @ lidar_to_cam, [[-0.004], [-0.076], [-0.27]]])
    p2 = np.array([[721.5377, 0, 609.5593, 44.857], [0, 721.5377, 172.854, 0.2163], [0, 0, 1, 0.0027]])
    calib = Calibration(p2, _rot(2, 0.005) @ _rot(0, 0.004), tr)
    write_calib(root / "calib" / f"{FID}.txt", calib)
    n = 3
    write_labels(
        root / "label_2" / f"{FID}.txt",
        Labels(
            np.array(["Car", "Pedestrian", "DontCare"]),
            np.array([0.0, 0.3, -1]),
            np.array([0, 1, -1]),
            np.array([-1.57, 0.2, -10]),
            np.array([[100, 150, 300, 250], [400, 160, 430, 260], [700, 170, 750, 200.0]]),
            np.array([[1.5, 1.6, 3.9], [1.8, 0.6, 0.8], [-1, -1, -1]]),
            np.array([[2.0, 1.7, 15.0], [-3.5, 1.6, 9.0], [-1000, -1000, -1000]]),
            np.array([1.5, -0.4, -10.0])[:n],
        ),
    )
    pose = np.eye(4)
    pose[:3, :3] = _rot(2, 0.3)
    pose[:3, 3] = [105.25, -3.5, 2.0]
    write_pose(root / "poses" / f"{FID}.txt", pose)
    (root / "ppscore").mkdir()
    np.save(root / "ppscore" / f"{FID}.npy", rng.uniform(0, 1, N_POINTS).astype(np.float32))
    write_traversals(
        root / "traversals.json",
        [
            Traversal("0", [FID, "000001"], [[105.25, -3.5, 2.0], [110.0, -3.4, 2.0]]),
            Traversal("1", ["000002"], [[105.5, -3.1, 2.0]]),
            Traversal("2", ["000003", "000004"], [[104.9, -3.8, 2.0], [109.7, -3.6, 2.1]]),
        ],
        generator={"preset": "test", "seed": 0},
        instances=[{"Car:moving": [3]}, {}, {}],
    )
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("000000\n000001\n000002\n")
    return root


def _dataset_ctx(folder: Path, part: str) -> dict:
    root = make_dataset(folder)
    rel = {
        "velodyne": f"velodyne/{FID}.bin",
        "point_labels": f"point_labels/{FID}.bin",
        "calib": f"calib/{FID}.txt",
        "label_2": f"label_2/{FID}.txt",
        "poses": f"poses/{FID}.txt",
        "ppscore": f"ppscore/{FID}.npy",
        "traversals": "traversals.json",
        "split": "ImageSets/train.txt",
    }[part]
    return {"root": root, "path": root / rel}


def read_frame(ctx):
    from rote.data import KittiDataset

    return KittiDataset(ctx["root"])[FID]


# --------------------------------------------------------------------------- text helpers


def _text(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise Invalid(f"not UTF-8 ({exc})") from None


def _finite_floats(tokens) -> list:
    try:
        values = [float(t) for t in tokens]
    except ValueError as exc:
        raise Invalid(f"not a number ({exc})") from None
    if not all(math.isfinite(v) for v in values):
        raise Invalid("NaN or inf")
    return values


def _check_rotation(rot, what):
    if np.abs(rot.T @ rot - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(rot) <= 0:
        raise Invalid(f"{what} is not a rotation")


def _drop(mapping, key) -> None:
    del mapping[key]


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and bool(np.array_equal(a, b))


# --------------------------------------------------------------------------- velodyne, point labels


def velodyne_reference(ctx, data):
    if len(data) % 16:
        raise Invalid("not whole 16-byte points")
    pts = np.frombuffer(data, "<f4").reshape(-1, 4)
    if not np.isfinite(pts).all():
        raise Invalid("NaN or inf")
    if len(pts) and np.abs(pts[:, :3]).max() > MAX_POINT_DISTANCE:
        raise Invalid("a point beyond any LiDAR's range")
    if len(pts) != N_POINTS:
        raise Invalid("not one point per point label")
    return Valid(pts)


def _records(data, dtype, rng, edit):
    """The file's values as `dtype`, edited, back as bytes (a binary file's own mutations)."""
    values = np.frombuffer(data[: len(data) // np.dtype(dtype).itemsize * np.dtype(dtype).itemsize], dtype).copy()
    return edit(values).tobytes()


def _set_value(dtype, value):
    def mutate(data, rng, ctx):
        def edit(v):
            if len(v):
                v[int(rng.integers(0, len(v)))] = value
            return v

        return _records(data, dtype, rng, edit)

    mutate.__name__ = f"set_{value}"
    return mutate


def _as_dtype(src, dst):
    def mutate(data, rng, ctx):
        return _records(data, src, rng, lambda v: v.astype(dst))

    mutate.__name__ = f"as_{np.dtype(dst).str}"
    return mutate


def _drop_record(size):
    def mutate(data, rng, ctx):
        k = int(rng.integers(0, max(1, len(data) // size))) * size
        return data[:k] + data[k + size :]

    return mutate


def _duplicate_record(size):
    def mutate(data, rng, ctx):
        k = int(rng.integers(0, max(1, len(data) // size))) * size
        return data[: k + size] + data[k:]

    return mutate


VELODYNE = Kind(
    "velodyne .bin",
    lambda f: _dataset_ctx(f, "velodyne"),
    read_frame,
    velodyne_reference,
    lambda frame, pts: _equal(frame.points, pts),
    mutators=[
        _set_value("<f4", np.nan),
        _set_value("<f4", np.inf),
        _set_value("<f4", -np.inf),
        _set_value("<f4", 3e38),
        _set_value("<f4", 2e4),
        _as_dtype("<f4", "<f8"),
        _as_dtype("<f4", "<f2"),
        _as_dtype("<f4", ">f4"),
        _as_dtype("<f4", "<i4"),
        _drop_record(16),
        _duplicate_record(16),
    ],
)


def point_labels_reference(ctx, data):
    if len(data) % 4:
        raise Invalid("not whole uint32 labels")
    raw = np.frombuffer(data, "<u4")
    if len(raw) != N_POINTS:
        raise Invalid("not one label per point")
    if not set((raw & 0xFFFF).tolist()) <= POINT_CLASS_IDS:
        raise Invalid("an unknown class id")
    return Valid(((raw & 0xFFFF), raw >> 16))


POINT_LABELS = Kind(
    "point_labels .bin",
    lambda f: _dataset_ctx(f, "point_labels"),
    read_frame,
    point_labels_reference,
    lambda frame, v: _equal(frame.point_labels[0], v[0]) and _equal(frame.point_labels[1], v[1]),
    mutators=[
        _set_value("<u4", 99),
        _set_value("<u4", 0xFFFFFFFF),
        _set_value("<u4", (7 << 16) | 10),
        _as_dtype("<u4", "<u2"),
        _as_dtype("<u4", "<u8"),
        _as_dtype("<u4", "<f4"),
        _drop_record(4),
        _duplicate_record(4),
    ],
)


# --------------------------------------------------------------------------- calib, labels, poses


def calib_reference(ctx, data):
    mats = {}
    for line in _text(data).splitlines():
        line = line.strip()
        if not line:
            continue
        if ":" not in line:
            raise Invalid("a line without 'NAME:'")
        key, rest = line.split(":", 1)
        key = key.strip()
        if key in mats:
            raise Invalid(f"{key} twice")
        mats[key] = np.array(_finite_floats(rest.split()))
    found = {}
    for name, keys, size in (
        ("P2", ("P2",), 12),
        ("R0", ("R0_rect", "R_rect"), 9),
        ("Tr", ("Tr_velo_to_cam", "Tr_velo_cam"), 12),
    ):
        key = next((k for k in keys if k in mats), None)
        if key is None or mats[key].size != size:
            raise Invalid(f"no {name} of {size} values")
        found[name] = mats[key]
    r0, tr = found["R0"].reshape(3, 3), found["Tr"].reshape(3, 4)
    _check_rotation(r0, "R0_rect")
    _check_rotation(tr[:, :3], "Tr_velo_to_cam")
    return Valid((found["P2"].reshape(3, 4), r0, tr))


def _same_calib(frame, v):
    return (
        _equal(frame.calib.P2, v[0]) and _equal(frame.calib.R0_rect, v[1]) and _equal(frame.calib.Tr_velo_to_cam, v[2])
    )


CALIB = Kind("calib .txt", lambda f: _dataset_ctx(f, "calib"), read_frame, calib_reference, _same_calib, text=True)


def labels_reference(ctx, data):
    rows = []
    for line in _text(data).splitlines():
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) not in (15, 16):
            raise Invalid("not 15 or 16 fields")
        v = _finite_floats(tokens[1:])
        if v[1] not in (-1, 0, 1, 2, 3):
            raise Invalid("occluded not in -1..3")
        if tokens[0] != "DontCare" and min(v[7:10]) < 0:
            raise Invalid("a negative size")
        rows.append((tokens[0], v))
    if len({len(v) for _, v in rows}) > 1:
        raise Invalid("scores on some lines only")
    return Valid(([n for n, _ in rows], np.array([v for _, v in rows]) if rows else np.zeros((0, 14))))


def _same_labels(frame, v):
    names, values = v
    lab = frame.labels
    if list(lab.names) != names:
        return False
    cols = [lab.truncated, lab.occluded, lab.alpha, lab.bbox, lab.dimensions, lab.location, lab.rotation_y]
    got = np.column_stack([np.asarray(c, float).reshape(len(names), -1) for c in cols]) if names else np.zeros((0, 14))
    if lab.score is not None:
        got = np.column_stack([got, lab.score])
    return _equal(got, values) if names else len(lab) == 0


LABELS = Kind(
    "label_2 .txt (rote.data)",
    lambda f: _dataset_ctx(f, "label_2"),
    read_frame,
    labels_reference,
    _same_labels,
    text=True,
)


def _read_eval_labels(ctx):
    from rote.eval.annotations import read_annos

    return read_annos(ctx["root"] / "label_2")


def _same_eval_labels(annos, v):
    names, values = v
    a = annos[0]
    if list(a["name"]) != names:
        return False
    if not names:
        return all(np.asarray(a[k]).size == 0 for k in ("bbox", "location", "dimensions"))
    got = np.column_stack(
        [
            a["truncated"],
            a["occluded"],
            a["alpha"],
            a["bbox"],
            a["dimensions"][:, [1, 2, 0]],
            a["location"],
            a["rotation_y"],
        ]
        + ([a["score"]] if "score" in a else [])
    )
    return _equal(got, values)


EVAL_LABELS = Kind(
    "label_2 .txt (rote.eval)",
    lambda f: _dataset_ctx(f, "label_2"),
    _read_eval_labels,
    labels_reference,
    _same_eval_labels,
    text=True,
)


def pose_reference(ctx, data):
    v = _finite_floats(_text(data).split())
    if len(v) not in (12, 16):
        raise Invalid("not 12 or 16 values")
    pose = np.eye(4)
    pose[: len(v) // 4] = np.reshape(v, (-1, 4))
    if np.abs(pose[3] - [0, 0, 0, 1]).max() > ROTATION_TOLERANCE:
        raise Invalid("last row not 0 0 0 1")
    _check_rotation(pose[:3, :3], "the rotation")
    return Valid(pose)


POSES = Kind(
    "poses .txt",
    lambda f: _dataset_ctx(f, "poses"),
    read_frame,
    pose_reference,
    lambda frame, pose: _equal(frame.pose, pose),
    text=True,
)


# --------------------------------------------------------------------------- PP-scores


def ppscore_reference(ctx, data):
    try:
        tau = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - whatever numpy makes of it, the file is broken
        raise Invalid(f"not a .npy ({exc})") from None
    if not isinstance(tau, np.ndarray) or tau.ndim != 1 or tau.dtype.kind != "f":
        raise Invalid("not a 1-D float array")
    if len(tau) != N_POINTS:
        raise Invalid("not one score per point")
    if not np.isfinite(tau).all() or (tau < 0).any() or (tau > 1).any():
        raise Invalid("a score outside [0, 1]")
    return Valid(tau)


def _npy_rewrite(edit, name):
    def mutate(data, rng, ctx):
        tau = np.load(io.BytesIO(data))
        buf = io.BytesIO()
        np.save(buf, edit(tau.copy(), rng))
        return buf.getvalue()

    mutate.__name__ = name
    return mutate


def _at_random(value):
    def edit(tau, rng):
        tau[int(rng.integers(0, len(tau)))] = value
        return tau

    return edit


def _read_ppscore(ctx):
    from rote.data import KittiDataset

    return KittiDataset(ctx["root"]).ppscore(FID)


PPSCORE = Kind(
    "ppscore .npy",
    lambda f: _dataset_ctx(f, "ppscore"),
    _read_ppscore,
    ppscore_reference,
    _equal,
    mutators=[
        _npy_rewrite(_at_random(np.nan), "nan"),
        _npy_rewrite(_at_random(np.inf), "inf"),
        _npy_rewrite(_at_random(1.5), "above_1"),
        _npy_rewrite(_at_random(-0.25), "below_0"),
        _npy_rewrite(lambda t, r: t.astype(np.float64), "float64"),
        _npy_rewrite(lambda t, r: t.astype(np.float16), "float16"),
        _npy_rewrite(lambda t, r: (t * 100).astype(np.int32), "int32"),
        _npy_rewrite(lambda t, r: t.astype(">f4"), "big_endian"),
        _npy_rewrite(lambda t, r: t[:-1], "one_short"),
        _npy_rewrite(lambda t, r: np.append(t, t[:1]), "one_long"),
        _npy_rewrite(lambda t, r: t.reshape(-1, 2), "2d"),
        _npy_rewrite(lambda t, r: t[:0], "empty_array"),
        _npy_rewrite(lambda t, r: np.array(t.tolist(), dtype=object).astype(str), "strings"),
    ],
)


# --------------------------------------------------------------------------- traversals.json, ImageSets


def traversals_reference(ctx, data):
    try:
        doc = json.loads(_text(data))
    except json.JSONDecodeError as exc:
        raise Invalid(f"not JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("traversals"), list):
        raise Invalid("no 'traversals' list")
    if doc.get("format", "rote-traversals/1") != "rote-traversals/1":
        raise Invalid("another format")
    out, seen = [], set()
    for i, t in enumerate(doc["traversals"]):
        if not isinstance(t, dict) or "frames" not in t or "positions" not in t:
            raise Invalid("a traversal without frames and positions")
        name, frames, pos = t.get("name", i), t["frames"], t["positions"]
        if isinstance(name, bool) or not isinstance(name, (str, int)):
            raise Invalid("a name that is not a str")
        if not isinstance(frames, list) or not all(isinstance(f, str) and f for f in frames):
            raise Invalid("frames not a list of str")
        if (
            not isinstance(pos, list)
            or len(pos) != len(frames)
            or not all(isinstance(p, list) and len(p) == 3 and all(type(x) in (int, float) for x in p) for p in pos)
        ):
            raise Invalid("positions not one [x, y, z] per frame")
        if not all(math.isfinite(x) for p in pos for x in p):
            raise Invalid("a NaN or inf position")
        if seen & set(frames) or len(set(frames)) != len(frames):
            raise Invalid("a frame twice")
        seen |= set(frames)
        out.append((str(name), frames, np.array(pos, float).reshape(-1, 3)))
    return Valid(out)


def _same_traversals(travs, v):
    return (
        travs is not None
        and len(travs) == len(v)
        and all(
            t.name == name and t.frames == frames and _equal(t.positions, pos)
            for t, (name, frames, pos) in zip(travs, v)
        )
    )


def _json_edit(edit, name):
    def mutate(data, rng, ctx):
        doc = json.loads(data)
        out = edit(doc, rng)
        return json.dumps(doc if out is None else out).encode()

    mutate.__name__ = name
    return mutate


def _in_traversal(key, value):
    def edit(doc, rng):
        t = doc["traversals"][int(rng.integers(0, len(doc["traversals"])))]
        t[key] = value(t[key], rng) if callable(value) else value

    return edit


def _in_position(value):
    def edit(doc, rng):
        t = doc["traversals"][int(rng.integers(0, len(doc["traversals"])))]
        row = t["positions"][int(rng.integers(0, len(t["positions"])))]
        row[int(rng.integers(0, 3))] = value

    return edit


def _frame_twice(doc, rng):
    doc["traversals"][1]["frames"].append(doc["traversals"][0]["frames"][0])
    doc["traversals"][1]["positions"].append([0, 0, 0])


TRAVERSAL_MUTATORS = [
    _json_edit(_in_traversal("frames", lambda f, r: f[0]), "frames_a_str"),
    _json_edit(_in_traversal("frames", lambda f, r: [int(x) for x in f]), "frames_ints"),
    _json_edit(_in_traversal("frames", lambda f, r: f[:-1] + [""]), "frame_empty"),
    _json_edit(_in_traversal("frames", lambda f, r: f[:-1]), "frame_dropped"),
    _json_edit(_in_traversal("positions", lambda p, r: [[str(x) for x in row] for row in p]), "positions_str"),
    _json_edit(_in_traversal("positions", lambda p, r: [row[:2] for row in p]), "positions_2d"),
    _json_edit(_in_traversal("positions", lambda p, r: p[0]), "positions_flat"),
    _json_edit(_in_traversal("name", [1]), "name_list"),
    _json_edit(_in_traversal("name", True), "name_bool"),
    _json_edit(_in_traversal("name", None), "name_null"),
    _json_edit(_in_position(float("nan")), "position_nan"),
    _json_edit(_in_position(float("inf")), "position_inf"),
    _json_edit(_in_position(True), "position_bool"),
    _json_edit(_in_position(None), "position_null"),
    _json_edit(_frame_twice, "frame_twice"),
    _json_edit(lambda d, r: _drop(d, "traversals"), "no_traversals"),
    _json_edit(lambda d, r: d.update(traversals={"0": d["traversals"][0]}), "traversals_a_dict"),
    _json_edit(lambda d, r: d.update(format="rote-traversals/2"), "other_format"),
    _json_edit(lambda d, r: d["traversals"].__setitem__(0, list(d["traversals"][0].values())), "traversal_a_list"),
    _json_edit(lambda d, r: d["traversals"], "top_level_list"),
]

TRAVERSALS = Kind(
    "traversals.json",
    lambda f: _dataset_ctx(f, "traversals"),
    lambda ctx: __import__("rote.data", fromlist=["KittiDataset"]).KittiDataset(ctx["root"]).traversals,
    traversals_reference,
    _same_traversals,
    text=True,
    mutators=TRAVERSAL_MUTATORS,
)


def split_reference(ctx, data):
    ids = [line.strip() for line in _text(data).splitlines() if line.strip()]
    if not ids:
        raise Invalid("no frame ids")
    if len(set(ids)) != len(ids):
        raise Invalid("a frame id twice")
    return Valid(ids)


SPLIT = Kind(
    "ImageSets split .txt",
    lambda f: _dataset_ctx(f, "split"),
    lambda ctx: __import__("rote.data", fromlist=["KittiDataset"]).KittiDataset(ctx["root"], "train").frame_ids,
    split_reference,
    lambda got, ids: list(got) == ids,
    text=True,
)


# --------------------------------------------------------------------------- detections


CAMERA_TRAIL = {
    "truncated": (),
    "occluded": (),
    "alpha": (),
    "bbox": (4,),
    "dimensions": (3,),
    "location": (3,),
    "rotation_y": (),
}
BOX_TRAIL = {"score": (), "boxes_lidar": (7,), **CAMERA_TRAIL}


def make_detections(rng=None, scans=3) -> list:
    rng = np.random.default_rng(11) if rng is None else rng
    dets = []
    for s in range(scans):
        n = [4, 0, 2][s % 3]
        boxes = np.column_stack([rng.uniform(0, 50, (n, 3)), rng.uniform(0.5, 4, (n, 3)), rng.uniform(-3, 3, n)])
        dets.append(
            {
                "frame_id": f"{s:06d}",
                "name": np.array(["Car", "Pedestrian", "Cyclist", "Car"][:n]),
                "score": rng.uniform(0, 1, n).astype(np.float32),
                "boxes_lidar": boxes.astype(np.float32),
                "truncated": np.zeros(n),
                "occluded": np.zeros(n),
                "alpha": rng.uniform(-3, 3, n),
                "bbox": rng.uniform(0, 500, (n, 4)),
                "dimensions": boxes[:, [3, 5, 4]],
                "location": boxes[:, :3],
                "rotation_y": boxes[:, 6],
                "metadata": {"note": "kept"},
            }
        )
    return dets


def _frame_key(fid):
    if isinstance(fid, (int, np.integer)) and not isinstance(fid, (bool, np.bool_)):
        if fid < 0:
            raise Invalid("a negative frame id")
        return f"{int(fid):06d}"
    if isinstance(fid, bytes):
        try:
            fid = fid.decode()
        except UnicodeDecodeError:
            raise Invalid("a frame id that is not text") from None
    if isinstance(fid, str) and fid:
        return str(fid)
    raise Invalid("a frame id that is neither a str nor an int")


def _names(value):
    try:
        names = np.asarray(value)
    except Exception:  # noqa: BLE001
        raise Invalid("names that are not an array") from None
    if names.ndim != 1:
        raise Invalid("names not 1-D")
    if names.size and names.dtype.kind not in "US":
        if names.dtype == object and all(isinstance(x, str) for x in names):
            names = names.astype(str)
        else:
            raise Invalid("names that are not str")
    names = names.astype(str)
    if names.size and np.ascontiguousarray(names).view(np.uint32).max() > 0x10FFFF:
        raise Invalid("a name that is not text")
    if names.size and (np.char.str_len(names) == 0).any():
        raise Invalid("an empty class name")
    return names


def detections_reference_of(obj) -> list:
    """The per-scan detections of the OpenPCDet layout (rote/data/detections.py's module doc), strictly."""
    if not isinstance(obj, (list, tuple)):
        raise Invalid("not a list of scans")
    out, seen = [], set()
    for det in obj:
        if not isinstance(det, Mapping) or not {"frame_id", "name", "score", "boxes_lidar"} <= set(det):
            raise Invalid("a scan without frame_id, name, score, boxes_lidar")
        key = _frame_key(det["frame_id"])
        if key in seen:
            raise Invalid("a frame twice")
        seen.add(key)
        names = _names(det["name"])
        scan = {"frame_id": key, "name": names}
        for field, trail in BOX_TRAIL.items():
            if field not in det:
                continue
            try:
                arr = np.asarray(det[field])
            except Exception:  # noqa: BLE001
                raise Invalid(f"{field} not an array") from None
            if arr.size == 0 and len(names) == 0 and arr.dtype.kind in "fiub":
                arr = arr.reshape((0, *trail))
            elif arr.size == 0 and len(names) == 0:
                arr = np.zeros((0, *trail))
            if arr.dtype.kind not in "fiub" or arr.shape != (len(names), *trail):
                raise Invalid(f"{field} of the wrong dtype or shape")
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                raise Invalid(f"NaN or inf in {field}")
            scan[field] = arr
        if (scan["boxes_lidar"][:, 3:6] < 0).any():
            raise Invalid("a negative box size")
        out.append(scan)
    return out


def _safe_unpickle(data):
    from rote.utils.safe_pickle import loads

    try:
        return loads(data, "<fuzz>")
    except ValueError as exc:
        raise Invalid(f"not a plain-data pickle ({exc})") from None


def _same_detections(got, want) -> bool:
    from rote.data.detections import frame_key

    return len(got) == len(want) and all(
        frame_key(g["frame_id"]) == w["frame_id"] and all(_equal(g[k], v) for k, v in w.items() if k != "frame_id")
        for g, w in zip(got, want)
    )


def _pickle_edit(edit, name):
    def mutate(data, rng, ctx):
        obj = _safe_unpickle(data)
        out = edit(obj, rng)
        return pickle.dumps(obj if out is None else out, protocol=4)

    mutate.__name__ = name
    return mutate


def _in_scan(field, change):
    def edit(dets, rng):
        det = dets[int(rng.choice([0, 2]))]  # scans with boxes
        det[field] = change(det[field], rng) if callable(change) else change

    return edit


def _element(value):
    def change(arr, rng):
        arr = np.array(arr, dtype=np.float64 if np.asarray(arr).dtype.kind != "f" else None)
        arr.flat[int(rng.integers(0, arr.size))] = value
        return arr

    return change


DETECTION_EDITS = [
    (_in_scan("score", _element(np.nan)), "score_nan"),
    (_in_scan("boxes_lidar", _element(np.inf)), "box_inf"),
    (_in_scan("location", _element(-np.inf)), "location_inf"),
    (_in_scan("bbox", _element(np.nan)), "bbox_nan"),
    (_in_scan("boxes_lidar", lambda b, r: np.concatenate([b[:, :3], -b[:, 3:6], b[:, 6:]], 1)), "negative_size"),
    (_in_scan("boxes_lidar", lambda b, r: b[:, :6]), "box_6_columns"),
    (_in_scan("boxes_lidar", lambda b, r: b.T.copy()), "box_transposed"),
    (_in_scan("boxes_lidar", lambda b, r: b.astype(str)), "box_strings"),
    (_in_scan("boxes_lidar", lambda b, r: b.astype(np.float64)), "box_float64"),
    (_in_scan("boxes_lidar", lambda b, r: b.astype(complex)), "box_complex"),
    (_in_scan("score", lambda s, r: s[:-1]), "score_short"),
    (_in_scan("score", lambda s, r: s[:, None]), "score_2d"),
    (_in_scan("score", lambda s, r: s.tolist()), "score_a_list"),
    (_in_scan("score", lambda s, r: np.array(s, dtype=object)), "score_objects"),
    (_in_scan("name", lambda n, r: np.arange(len(n))), "name_ints"),
    (_in_scan("name", lambda n, r: np.where(np.arange(len(n)) == 0, "", n)), "name_empty"),
    (_in_scan("name", lambda n, r: list(n)), "name_a_list"),
    (_in_scan("name", lambda n, r: n.astype("S")), "name_bytes"),
    (_in_scan("frame_id", 3.0), "frame_float"),
    (_in_scan("frame_id", None), "frame_none"),
    (_in_scan("frame_id", -4), "frame_negative"),
    (_in_scan("frame_id", 2), "frame_int_twice"),
    (_in_scan("frame_id", ""), "frame_empty"),
    (lambda d, r: _drop(d[0], "score"), "no_score"),
    (lambda d, r: d.append(dict(d[0])), "scan_twice"),
    (lambda d, r: {"scans": d}, "a_dict"),
    (lambda d, r: tuple(d), "a_tuple"),
    (lambda d, r: "result", "a_str"),
    (lambda d, r: [], "no_scans"),
    (lambda d, r: d + [5], "an_int_scan"),
]


def _write_pickle(folder: Path, name: str, obj) -> dict:
    path = folder / name
    path.write_bytes(pickle.dumps(obj, protocol=4))
    return {"path": path}


def _load_detections(ctx):
    from rote.data.detections import load_detections

    return load_detections(ctx["path"])


DETECTIONS_PKL = Kind(
    "detections .pkl (rote.data.detections)",
    lambda f: _write_pickle(f, "result.pkl", make_detections()),
    _load_detections,
    lambda ctx, data: Valid(detections_reference_of(_safe_unpickle(data))),
    _same_detections,
    mutators=[_pickle_edit(e, n) for e, n in DETECTION_EDITS],
)


def npz_reference(ctx, data):
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # noqa: BLE001
        raise Invalid(f"not an .npz ({exc})") from None
    if str(arrays.get("__format__")) != "rote-detections/1" or "__counts__" not in arrays:
        raise Invalid("not a rote detections .npz")
    counts = arrays["__counts__"]
    if counts.ndim != 1 or counts.dtype.kind not in "iu" or (counts < 0).any():
        raise Invalid("counts not non-negative integers")
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(int)
    scans = [{} for _ in counts]
    for key, value in arrays.items():
        kind, _, name = key.partition("/")
        if kind not in ("box", "scan"):
            continue
        rows = offsets[-1] if kind == "box" else len(scans)
        if value.ndim == 0 or value.shape[0] != rows:
            raise Invalid(f"{key} of the wrong length")
        for i, s in enumerate(scans):
            s[name] = (
                value[offsets[i] : offsets[i + 1]]
                if kind == "box"
                else value[i].item()
                if value[i].ndim == 0
                else value[i]
            )
    return Valid(detections_reference_of(scans))


def _write_npz(folder: Path) -> dict:
    from rote.data.detections import save_detections

    path = folder / "result.npz"
    save_detections([{k: v for k, v in d.items() if k != "metadata"} for d in make_detections()], path)
    return {"path": path}


def _npz_edit(edit, name):
    def mutate(data, rng, ctx):
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        edit(arrays, rng)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    mutate.__name__ = name
    return mutate


def _npz_set(key, change):
    def edit(arrays, rng):
        arrays[key] = change(arrays[key], rng)

    return edit


NPZ_MUTATORS = [
    _npz_edit(e, n)
    for e, n in [
        (_npz_set("__counts__", lambda c, r: c.astype(float) + 0.5), "counts_float"),
        (_npz_set("__counts__", lambda c, r: c[:, None]), "counts_2d"),
        (_npz_set("__counts__", lambda c, r: c - 5), "counts_negative"),
        (_npz_set("__counts__", lambda c, r: c + 1), "counts_too_many"),
        (_npz_set("__counts__", lambda c, r: np.asarray(c.sum())), "counts_0d"),
        (lambda a, r: _drop(a, "__counts__"), "no_counts"),
        (lambda a, r: _drop(a, "__format__"), "no_format"),
        (_npz_set("__format__", lambda c, r: np.array("rote-detections/0")), "other_format"),
        (_npz_set("box/score", lambda c, r: np.where(np.arange(len(c)) == 1, np.nan, c)), "score_nan"),
        (_npz_set("box/boxes_lidar", lambda c, r: c[:-1]), "boxes_short"),
        (_npz_set("box/boxes_lidar", lambda c, r: np.asarray(c[0, 0])), "boxes_0d"),
        (_npz_set("scan/frame_id", lambda c, r: np.asarray(c[0])), "frames_0d"),
        (_npz_set("scan/frame_id", lambda c, r: np.arange(len(c))), "frames_ints"),
        (_npz_set("scan/frame_id", lambda c, r: np.array([c[0]] * len(c))), "frames_twice"),
        (_npz_set("box/name", lambda c, r: np.arange(len(c))), "names_ints"),
    ]
]

DETECTIONS_NPZ = Kind(
    "detections .npz (rote.data.detections)",
    _write_npz,
    _load_detections,
    npz_reference,
    _same_detections,
    mutators=NPZ_MUTATORS,
)


EVAL_COLUMNS = {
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


def eval_result_reference(ctx, data):
    obj = _safe_unpickle(data)
    if not isinstance(obj, (list, tuple)) or not obj:
        raise Invalid("not a non-empty list of scans")
    if not all(isinstance(a, Mapping) and "name" in a for a in obj):
        raise Invalid("a scan without 'name'")
    present = [f for f in EVAL_COLUMNS if any(f in a for a in obj)]
    out = []
    for a in obj:
        try:
            names = np.asarray(a["name"])
        except Exception:  # noqa: BLE001
            raise Invalid("names not an array") from None
        if names.ndim != 1 or (names.size and not (names.dtype.kind in "US" or all(isinstance(x, str) for x in names))):
            raise Invalid("names not 1-D str")
        if names.dtype.kind == "U" and names.size and np.ascontiguousarray(names).view(np.uint32).max() > 0x10FFFF:
            raise Invalid("a name that is not text")
        n = len(names)
        scan = {"frame_id": str(a["frame_id"]) if "frame_id" in a else None, "name": names.astype(str)}
        for f in present:
            if f not in a:
                raise Invalid(f"{f} in some scans only")
            try:
                arr = np.asarray(a[f])
            except (TypeError, ValueError):
                raise Invalid(f"{f} not numbers") from None
            if arr.size and arr.dtype.kind not in "fiub":
                raise Invalid(f"{f} not real numbers")
            arr = arr.astype(np.float64)
            cols = EVAL_COLUMNS[f]
            if f == "boxes_lidar" and arr.ndim == 2 and arr.shape[1] > cols:
                arr = arr[:, :cols]
            if arr.size == 0 and n == 0:
                arr = arr.reshape((0, cols) if cols else (0,))
            if cols == 0 and arr.ndim == 2 and arr.shape[1] == 1:
                arr = arr[:, 0]
            if arr.shape != ((n, cols) if cols else (n,)) or not np.isfinite(arr).all():
                raise Invalid(f"{f} of the wrong shape, or NaN")
            if f == "dimensions" and (arr[np.char.lower(names.astype(str)) != "dontcare"] < 0).any():
                raise Invalid("a negative size")
            scan[f] = arr
        out.append(scan)
    return Valid(out)


def _read_eval_result(ctx):
    from rote.eval.annotations import read_annos

    return read_annos(ctx["path"])


def _same_field(got, want) -> bool:
    """An evaluation field as read (any numeric layout) against the reference's float64 rows."""
    got = np.asarray(got, np.float64)
    if want.size == 0:
        return got.size == 0
    got = got.reshape(want.shape[0], -1)[:, : want.reshape(want.shape[0], -1).shape[1]]
    return _equal(got, want.reshape(want.shape[0], -1))


def _same_eval_result(got, want):
    return len(got) == len(want) and all(
        g.get("frame_id") == w["frame_id"]
        and list(np.asarray(g["name"]).astype(str)) == list(w["name"])
        and all(_same_field(g[k], v) for k, v in w.items() if k not in ("frame_id", "name"))
        for g, w in zip(got, want)
    )


EVAL_RESULT = Kind(
    "result.pkl (rote.eval)",
    lambda f: _write_pickle(f, "result.pkl", make_detections()),
    _read_eval_result,
    eval_result_reference,
    _same_eval_result,
    mutators=[_pickle_edit(e, n) for e, n in DETECTION_EDITS],
)


# --------------------------------------------------------------------------- YAML configs


def _leaf_paths(doc, prefix=()):
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _leaf_paths(v, prefix + (k,))
    elif isinstance(doc, list) and doc:
        for i, v in enumerate(doc):
            yield from _leaf_paths(v, prefix + (i,))
    else:
        yield prefix


def _replace_at(doc, path, value):
    for k in path[:-1]:
        doc = doc[k]
    doc[path[-1]] = value(doc[path[-1]]) if callable(value) else value


LEAF_VALUES = [
    float("nan"),
    float("inf"),
    float("-inf"),
    lambda v: v + 0.5 if isinstance(v, (int, float)) else 0.5,
    "x",
    [1, 2],
    {"a": 1},
    None,
    True,
    10**30,
    -1,
    0,
    lambda v: str(v),
    "2024-13-01",
]


def _config_edit(doc, rng):
    paths = list(_leaf_paths(doc))
    path = paths[int(rng.integers(0, len(paths)))]
    choice = int(rng.integers(0, len(LEAF_VALUES) + 2))
    if choice == len(LEAF_VALUES):  # delete a key
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        if isinstance(parent, dict):
            del parent[path[-1]]
        else:
            parent.pop()
    elif choice == len(LEAF_VALUES) + 1:  # an unknown key
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        (parent if isinstance(parent, dict) else doc)["unknown_key"] = 1
    else:
        _replace_at(doc, path, LEAF_VALUES[choice])


def _yaml_edit(data, rng, ctx):
    import yaml

    doc = yaml.safe_load(data.decode())
    _config_edit(doc, rng)
    return yaml.safe_dump(doc, sort_keys=False).encode()


def config_reference(ctx, data):
    import yaml

    try:
        doc = yaml.safe_load(_text(data))
    except (yaml.YAMLError, ValueError) as exc:
        raise Invalid(f"not YAML ({exc})") from None
    if not isinstance(doc, dict):
        raise Invalid("not a mapping")
    return Maybe(doc)


def _numbers_like(cfg, ref) -> bool:
    """Every number of `cfg` finite, and whole where the shipped config has a whole number."""
    if isinstance(cfg, dict):
        return all(_numbers_like(v, ref.get(k) if isinstance(ref, dict) else None) for k, v in cfg.items())
    if isinstance(cfg, list):
        items = ref if isinstance(ref, list) else []
        return all(_numbers_like(v, items[min(i, len(items) - 1)] if items else None) for i, v in enumerate(cfg))
    if isinstance(cfg, float):
        return math.isfinite(cfg) and not (isinstance(ref, int) and not isinstance(ref, bool))
    return True


def _config_kind(name: str, shipped: str, loader: str) -> Kind:
    def setup(folder):
        from rote.models.config import CONFIG_DIR

        path = folder / "config.yaml"
        path.write_bytes((CONFIG_DIR / shipped).read_bytes())
        SHIPPED.setdefault(shipped, _shipped(shipped))
        return {"path": path}

    def read(ctx):

        module, func = loader.rsplit(".", 1)
        return getattr(__import__(module, fromlist=[func]), func)(ctx["path"])

    def same(cfg, doc):
        return cfg == doc and _numbers_like(cfg, SHIPPED[shipped])

    return Kind(name, setup, read, config_reference, same, text=True, mutators=[_yaml_edit] * 4, cost=4)


SHIPPED = {}  # the shipped configs, read once


def _shipped(name: str) -> dict:
    import yaml

    from rote.models.config import CONFIG_DIR

    return yaml.safe_load((CONFIG_DIR / name).read_text())


# The complete shipped files (the small ones name a base: the reference, which reads one file, does not merge).
POINTRCNN_CONFIG = _config_kind("PointRCNN config .yaml", "pointrcnn_paper.yaml", "rote.models.config.load_config")
PVRCNN_CONFIG = _config_kind("PV-RCNN config .yaml", "pvrcnn_paper.yaml", "rote.models.pvrcnn.load_pvrcnn_config")


# The demo's complete preset (`full`; `small` names a base), read as `rote demo --preset FILE` reads it.
def _demo_preset_setup(folder):
    from rote.apps.demo.settings import DEMO_PRESETS, REFERENCE_PRESET
    from rote.models.config import CONFIG_DIR

    shipped = DEMO_PRESETS[REFERENCE_PRESET]
    path = folder / "preset.yaml"
    path.write_bytes((CONFIG_DIR / shipped).read_bytes())
    SHIPPED.setdefault(shipped, _shipped(shipped))
    return {"path": path, "shipped": shipped}


def _read_demo_preset(ctx):
    from rote.apps.demo import demo_settings

    settings = demo_settings(ctx["path"])
    settings.pop("preset")
    return settings


DEMO_PRESET = Kind(
    "demo preset .yaml",
    _demo_preset_setup,
    _read_demo_preset,
    config_reference,
    lambda cfg, doc: cfg == doc and _numbers_like(cfg, SHIPPED["demo_full.yaml"]),
    text=True,
    mutators=[_yaml_edit] * 4,
    cost=4,
)


# --------------------------------------------------------------------------- checkpoints


def tiny_pointrcnn_config() -> dict:
    """`small` shrunk so that a model builds in milliseconds (as tests/test_models.py)."""
    from rote.models import load_config

    cfg = load_config("small")
    m = cfg["model"]
    m["backbone"]["sa"] = [
        {"npoint": 64, "radii": [1.0], "nsamples": [8], "mlps": [[8]]},
        {"npoint": 16, "radii": [2.0], "nsamples": [8], "mlps": [[16]]},
    ]
    m["backbone"]["fp"] = [[16], [16]]
    m["point_head"]["cls_fc"] = [16]
    m["point_head"]["reg_fc"] = [16]
    rh = m["roi_head"]
    rh.update(num_points=16, xyz_up=[8])
    rh["sa"] = [
        {"npoint": 4, "radius": 0.6, "nsample": 8, "mlp": [8, 16]},
        {"npoint": None, "radius": 100.0, "nsample": 8, "mlp": [16, 16]},
    ]
    rh["cls_fc"] = [16]
    rh["reg_fc"] = [16]
    return cfg


def _checkpoint_setup(folder: Path) -> dict:
    import torch

    from rote.models import PointRCNN
    from rote.training.trainer import save_checkpoint

    torch.manual_seed(0)
    model = PointRCNN(tiny_pointrcnn_config())
    path = save_checkpoint(folder / "model.pt", model.checkpoint())
    return {
        "path": path,
        "state": {k: v.clone() for k, v in model.state_dict().items()},
        "config": model.checkpoint()["config"],
        "format": model.checkpoint_format,
    }


def checkpoint_reference(ctx, data):
    import torch

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            for info in archive.infolist():
                archive.read(info)  # checks the record's CRC-32
        ckpt = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001
        raise Invalid(f"not an intact checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") not in ("rote.PointRCNN/1", "rote.PVRCNN/1"):
        raise Invalid("not a rote checkpoint")
    weights, state = ckpt.get("model"), ctx["state"]
    if not isinstance(ckpt.get("config"), dict) or not isinstance(weights, dict) or set(weights) != set(state):
        raise Invalid("no config, or other weights")
    for k, v in state.items():
        w = weights[k]
        if not isinstance(w, torch.Tensor) or w.shape != v.shape or w.dtype != v.dtype:
            raise Invalid(f"weight {k} of another shape or dtype")
        if w.is_floating_point() and not torch.isfinite(w).all():
            raise Invalid(f"NaN or inf in {k}")
    same_model = ckpt["config"] == ctx["config"] and ckpt["format"] == ctx["format"]
    return (Valid if same_model else Maybe)(weights)


def _same_weights(model, weights) -> bool:
    import torch

    state = model.state_dict()
    return set(state) == set(weights) and all(torch.equal(state[k], weights[k]) for k in state)


def _ckpt_edit(edit, name):
    def mutate(data, rng, ctx):
        import torch

        ckpt = torch.load(io.BytesIO(data), weights_only=True)
        out = edit(ckpt, rng)
        buf = io.BytesIO()
        torch.save(ckpt if out is None else out, buf)
        return buf.getvalue()

    mutate.__name__ = name
    return mutate


def _a_weight(change, floating=True):
    def edit(ckpt, rng):
        names = [k for k, v in ckpt["model"].items() if v.is_floating_point() == floating and v.numel()]
        k = names[int(rng.integers(0, len(names)))]
        ckpt["model"][k] = change(ckpt["model"][k].clone(), rng)

    return edit


def _weight_value(value):
    def change(t, rng):
        t.view(-1)[int(rng.integers(0, t.numel()))] = value
        return t

    return change


CHECKPOINT_MUTATORS = [
    _ckpt_edit(e, n)
    for e, n in [
        (_a_weight(_weight_value(float("nan"))), "weight_nan"),
        (_a_weight(_weight_value(float("inf"))), "weight_inf"),
        (_a_weight(lambda t, r: t.double()), "weight_float64"),
        (_a_weight(lambda t, r: t.half()), "weight_float16"),
        (_a_weight(lambda t, r: t.to(__import__("torch").int32)), "weight_int"),
        (_a_weight(lambda t, r: t.reshape(-1)[:-1] if t.numel() > 1 else t.reshape(1, 1)), "weight_shape"),
        (_a_weight(lambda t, r: t.float(), floating=False), "counter_float"),
        (lambda c, r: _drop(c["model"], next(iter(c["model"]))), "weight_missing"),
        (lambda c, r: c["model"].update(extra=__import__("torch").zeros(2)), "weight_unknown"),
        (lambda c, r: c.update(format="rote.PVRCNN/1"), "format_pvrcnn"),
        (lambda c, r: c.update(format="other/1"), "format_other"),
        (lambda c, r: _drop(c, "config"), "no_config"),
        (lambda c, r: c.update(config="small"), "config_a_str"),
        (lambda c, r: c.update(model=list(c["model"].values())), "weights_a_list"),
        (lambda c, r: _config_edit(c["config"], r), "config_edit"),
        (lambda c, r: _config_edit(c["config"], r), "config_edit"),
        (lambda c, r: [c], "a_list"),
    ]
]


def _load_model(ctx):
    from rote.models import load_model

    return load_model(ctx["path"])


CHECKPOINT = Kind(
    "checkpoint .pt",
    _checkpoint_setup,
    _load_model,
    checkpoint_reference,
    _same_weights,
    mutators=CHECKPOINT_MUTATORS,
    cost=4,
)


KINDS = [
    VELODYNE,
    POINT_LABELS,
    CALIB,
    LABELS,
    EVAL_LABELS,
    POSES,
    PPSCORE,
    TRAVERSALS,
    SPLIT,
    DETECTIONS_PKL,
    DETECTIONS_NPZ,
    EVAL_RESULT,
    POINTRCNN_CONFIG,
    PVRCNN_CONFIG,
    DEMO_PRESET,
    CHECKPOINT,
]
