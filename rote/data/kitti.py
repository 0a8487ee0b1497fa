"""Readers and writers of the KITTI object layout's files, plus rote's extras.

KITTI (Geiger et al., 2012) conventions:

* ``velodyne/NNNNNN.bin``: float32 ``x y z intensity`` per point, LiDAR frame
  (x forward, y left, z up).
* ``calib/NNNNNN.txt``: ``P0..P3`` (3x4 camera projections, rectified),
  ``R0_rect`` (3x3), ``Tr_velo_to_cam`` (3x4), ``Tr_imu_to_velo`` (3x4).
  A LiDAR point p maps to rectified camera coordinates ``R0_rect @ Tr_velo_to_cam @ [p, 1]``
  and to the left colour image with ``P2``.
* ``label_2/NNNNNN.txt``: one object per line,
  ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y [score]``,
  rectified camera frame (x right, y down, z forward), ``(x, y, z)`` the
  bottom centre of the box, ``rotation_y`` about the camera's y axis.

rote's additions (same frame numbering):

* ``poses/NNNNNN.txt``: the 4x4 sensor-to-world pose of the scan.
* ``point_labels/NNNNNN.bin``: one uint32 per point of the scan, in its point
  order: the class id (:data:`POINT_CLASSES`) in the low 16 bits and the
  instance id (0 = none) in the high 16 bits, as SemanticKITTI stores them.
* ``ppscore/NNNNNN.npy``: the scan's PP-scores (``rote ppscore``), one float
  in [0, 1] per point, in its point order.

A file that breaks its format is a ValueError naming the file (a missing one
a FileNotFoundError): sizes that are not whole records, text that is not
UTF-8, NaN or inf anywhere, rotations that are not rotations, class ids and
occlusion levels outside their sets, points farther than
:data:`MAX_POINT_DISTANCE` (a corrupt file, or float64 values read as
float32). See docs/reliability.md, "Broken files".
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

from rote.utils.atomic import atomic_write_bytes, atomic_write_text


class PointClass(IntEnum):
    """Class ids of point_labels (the low 16 bits): the one definition.
    Background classes first, then the three object classes of the KITTI
    benchmark."""

    UNLABELED = 0
    ROAD = 1
    SIDEWALK = 2
    BUILDING = 3
    WALL = 4
    POLE = 5
    VEGETATION = 6
    TERRAIN = 7
    CAR = 10
    PEDESTRIAN = 11
    CYCLIST = 12

    @property
    def label(self) -> str:
        """The name point_labels files and reports use: KITTI's for the
        object classes ("Car"), lower case for the background ("road")."""
        return self.name.capitalize() if self >= PointClass.CAR else self.name.lower()


POINT_CLASSES = {int(c): c.label for c in PointClass}
POINT_CLASS_IDS = {name: cid for cid, name in POINT_CLASSES.items()}
OBJECT_POINT_CLASSES = (int(PointClass.CAR), int(PointClass.PEDESTRIAN), int(PointClass.CYCLIST))


# No LiDAR return is 10 km from its sensor: a larger coordinate in a scan
# means a corrupt file (or float64 values read as float32).
MAX_POINT_DISTANCE = 10_000.0
# How far R^T R of a stored rotation may be from I (files keep 6+ digits).
ROTATION_TOLERANCE = 1e-3


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise FileNotFoundError(f"missing {what}: {path}")
    return path


def _read_text(path: Path) -> str:
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None


def _rotation_error(rot: np.ndarray) -> str | None:
    """Why `rot` (3x3) is not a rotation, or None."""
    err = float(np.abs(rot.T @ rot - np.eye(3)).max())
    if err > ROTATION_TOLERANCE:
        return f"R^T R differs from I by {err:.3g}"
    if np.linalg.det(rot) < 0:
        return "it is a reflection (determinant -1)"
    return None


def _whole_records(path: Path, record: int, what: str) -> int:
    size = path.stat().st_size
    if size % record:
        raise ValueError(f"{path}: size {size} bytes is not a multiple of {record} ({what})")
    return size // record


# --------------------------------------------------------------------------- velodyne


def read_velodyne(path) -> np.ndarray:
    """float32 (N, 4): x y z intensity, LiDAR frame."""
    path = _require(Path(path), "velodyne scan")
    _whole_records(path, 16, "float32 x y z intensity")
    pts = np.fromfile(path, dtype="<f4").reshape(-1, 4).astype(np.float32, copy=False)
    # Whole-array reductions first (4x faster than per-row ones, and every
    # job reads each scan several times); the rows are searched only for the
    # message. A NaN makes both comparisons false.
    xyz = pts[:, :3]
    if np.isfinite(pts).all() and (
        not len(pts) or (xyz.max() <= MAX_POINT_DISTANCE and xyz.min() >= -MAX_POINT_DISTANCE)
    ):
        return pts
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise ValueError(f"{path}: point {int(np.flatnonzero(bad)[0])} has a NaN or inf value")
    far = np.abs(pts[:, :3]).max(axis=1, initial=0.0) > MAX_POINT_DISTANCE
    if far.any():
        i = int(np.flatnonzero(far)[0])
        raise ValueError(
            f"{path}: point {i} lies {np.abs(pts[i, :3]).max():.3g} m from the sensor, more than "
            f"{MAX_POINT_DISTANCE:g} m (a corrupt file, or float64 values read as float32)"
        )
    return pts


def write_velodyne(path, points) -> Path:
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"velodyne points must be (N, 4) x y z intensity, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise ValueError("velodyne points contain NaN or inf")
    return atomic_write_bytes(path, pts.astype("<f4").tobytes())


# --------------------------------------------------------------------------- calibration


def _fmt_matrix(m) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(m, dtype=np.float64).ravel())


@dataclass
class Calibration:
    """KITTI calibration of one frame. ``extra`` keeps the other matrices of
    the file (P0, P1, P3, Tr_imu_to_velo) so that a file round-trips."""

    P2: np.ndarray  # (3, 4)
    R0_rect: np.ndarray  # (3, 3)
    Tr_velo_to_cam: np.ndarray  # (3, 4)
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        for name, shape in (("P2", (3, 4)), ("R0_rect", (3, 3)), ("Tr_velo_to_cam", (3, 4))):
            m = np.asarray(getattr(self, name), dtype=np.float64)
            if m.shape != shape:
                raise ValueError(f"calibration {name} must be {shape[0]}x{shape[1]}, got shape {m.shape}")
            if not np.isfinite(m).all():
                raise ValueError(f"calibration {name} has non-finite values")
            setattr(self, name, m)
        for name, rot in (("R0_rect", self.R0_rect), ("Tr_velo_to_cam", self.Tr_velo_to_cam[:, :3])):
            why = _rotation_error(rot)
            if why:
                raise ValueError(f"calibration {name} is not a rotation ({why})")

    # LiDAR -> rectified camera as one 4x4 matrix.
    @property
    def velo_to_rect(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :4] = self.R0_rect @ self.Tr_velo_to_cam
        return m

    def lidar_to_rect(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)[:, :3]
        m = self.velo_to_rect
        return p @ m[:3, :3].T + m[:3, 3]

    def rect_to_lidar(self, points) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)[:, :3]
        inv = np.linalg.inv(self.velo_to_rect)
        return p @ inv[:3, :3].T + inv[:3, 3]

    def rect_to_image(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) in image 2 and depth (N,) of rectified points."""
        p = np.asarray(points, dtype=np.float64)[:, :3]
        uvw = p @ self.P2[:, :3].T + self.P2[:, 3]
        depth = uvw[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / depth[:, None]
        return uv, depth

    def boxes_lidar_to_camera(self, boxes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LiDAR boxes (K, 7: x y z dx dy dz heading, z = centre) to KITTI
        ``location`` (bottom centre, rectified camera), ``dimensions``
        (h w l) and ``rotation_y``."""
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        bottom = b[:, :3].copy()
        bottom[:, 2] -= b[:, 5] / 2
        loc = self.lidar_to_rect(bottom)
        dims = b[:, [5, 4, 3]]
        # The heading direction in the camera frame; rotation_y turns the
        # camera x axis onto it about y: direction = (cos ry, 0, -sin ry).
        rot = self.velo_to_rect[:3, :3]
        d = np.column_stack([np.cos(b[:, 6]), np.sin(b[:, 6]), np.zeros(len(b))]) @ rot.T
        ry = _wrap_angle(np.arctan2(-d[:, 2], d[:, 0]))
        return loc, dims, ry

    def boxes_camera_to_lidar(self, location, dimensions, rotation_y) -> np.ndarray:
        """Inverse of :meth:`boxes_lidar_to_camera`: (K, 7) LiDAR boxes."""
        loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
        hwl = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
        ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1)
        bottom = self.rect_to_lidar(loc)
        rot = self.velo_to_rect[:3, :3]
        d = np.column_stack([np.cos(ry), np.zeros(len(ry)), -np.sin(ry)]) @ np.linalg.inv(rot).T
        heading = _wrap_angle(np.arctan2(d[:, 1], d[:, 0]))
        centre = bottom.copy()
        centre[:, 2] += hwl[:, 0] / 2
        return np.column_stack([centre, hwl[:, 2], hwl[:, 1], hwl[:, 0], heading])


def _wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def read_calib(path) -> Calibration:
    path = _require(Path(path), "calibration file")
    mats = {}
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        line = line.strip()
        if not line:
            continue
        key, sep, rest = line.partition(":")
        key = key.strip()
        if not sep:
            raise ValueError(f"{path}:{lineno}: expected 'NAME: values', got {line[:60]!r}")
        if key in mats:
            raise ValueError(f"{path}:{lineno}: {key} is given twice")
        try:
            mats[key] = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value in {key}") from None
        if not np.isfinite(mats[key]).all():
            raise ValueError(f"{path}:{lineno}: {key} has a NaN or inf value")
    # Some converted sets name the matrices R_rect / Tr_velo_cam.
    aliases = {"R0_rect": ("R0_rect", "R_rect"), "Tr_velo_to_cam": ("Tr_velo_to_cam", "Tr_velo_cam")}
    found = {}
    for name, shape in (("P2", (3, 4)), ("R0_rect", (3, 3)), ("Tr_velo_to_cam", (3, 4))):
        key = next((k for k in aliases.get(name, (name,)) if k in mats), None)
        if key is None:
            raise ValueError(f"{path}: no {name} in the calibration file (has: {', '.join(mats) or 'nothing'})")
        if mats[key].size != shape[0] * shape[1]:
            raise ValueError(f"{path}: {key} has {mats[key].size} values, expected {shape[0] * shape[1]}")
        found[name] = mats.pop(key).reshape(shape)
    try:
        return Calibration(found["P2"], found["R0_rect"], found["Tr_velo_to_cam"], extra=mats)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def write_calib(path, calib: Calibration) -> Path:
    extra = dict(calib.extra)
    p = {k: extra.pop(k, calib.P2) for k in ("P0", "P1")}
    p3 = extra.pop("P3", calib.P2)
    imu = extra.pop("Tr_imu_to_velo", np.hstack([np.eye(3), np.zeros((3, 1))]))
    lines = [
        f"P0: {_fmt_matrix(p['P0'])}",
        f"P1: {_fmt_matrix(p['P1'])}",
        f"P2: {_fmt_matrix(calib.P2)}",
        f"P3: {_fmt_matrix(p3)}",
        f"R0_rect: {_fmt_matrix(calib.R0_rect)}",
        f"Tr_velo_to_cam: {_fmt_matrix(calib.Tr_velo_to_cam)}",
        f"Tr_imu_to_velo: {_fmt_matrix(imu)}",
    ]
    lines += [f"{k}: {_fmt_matrix(v)}" for k, v in extra.items()]
    return atomic_write_text(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------- labels


@dataclass
class Labels:
    """The objects of one KITTI label file, as arrays (one row per object)."""

    names: np.ndarray  # (K,) str
    truncated: np.ndarray  # (K,) float
    occluded: np.ndarray  # (K,) int: 0 visible, 1 partly, 2 largely occluded, 3 unknown
    alpha: np.ndarray  # (K,)
    bbox: np.ndarray  # (K, 4) x1 y1 x2 y2, pixels
    dimensions: np.ndarray  # (K, 3) h w l
    location: np.ndarray  # (K, 3) bottom centre, rectified camera frame
    rotation_y: np.ndarray  # (K,)
    score: np.ndarray | None = None  # (K,) for detections

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def empty(cls) -> Labels:
        return cls(
            np.zeros(0, dtype="<U16"),
            np.zeros(0),
            np.zeros(0, int),
            np.zeros(0),
            np.zeros((0, 4)),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros(0),
        )

    def select(self, mask) -> Labels:
        m = np.asarray(mask)
        return Labels(
            self.names[m],
            self.truncated[m],
            self.occluded[m],
            self.alpha[m],
            self.bbox[m],
            self.dimensions[m],
            self.location[m],
            self.rotation_y[m],
            None if self.score is None else self.score[m],
        )

    def boxes_lidar(self, calib: Calibration) -> np.ndarray:
        """(K, 7) LiDAR-frame boxes (x y z dx dy dz heading, z = centre)."""
        if not len(self):
            return np.zeros((0, 7))
        return calib.boxes_camera_to_lidar(self.location, self.dimensions, self.rotation_y)


def read_labels(path) -> Labels:
    path = _require(Path(path), "label file")
    rows = []
    for lineno, line in enumerate(_read_text(path).splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (15, 16):
            raise ValueError(f"{path}:{lineno}: a KITTI label line has 15 fields (16 with a score), got {len(parts)}")
        try:
            values = [float(v) for v in parts[1:]]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric field in {line[:60]!r}") from None
        why = label_line_error(parts[0], values)
        if why:
            raise ValueError(f"{path}:{lineno}: {why}")
        rows.append((parts[0], values))
    if not rows:
        return Labels.empty()
    if len({len(v) for _, v in rows}) != 1:
        raise ValueError(f"{path}: some lines have a score and some do not")
    names = np.array([n for n, _ in rows])
    v = np.array([r for _, r in rows], dtype=np.float64)
    return Labels(
        names,
        v[:, 0],
        v[:, 1].astype(int),
        v[:, 2],
        v[:, 3:7],
        v[:, 7:10],
        v[:, 10:13],
        v[:, 13],
        v[:, 14] if v.shape[1] == 15 else None,
    )


def label_line_error(name: str, values) -> str | None:
    """Why the numbers of a KITTI label line (after the type) are out of
    their ranges, or None: all finite, ``occluded`` a whole number in -1..3
    (-1 for DontCare), sizes not negative (but DontCare's -1)."""
    if not all(np.isfinite(values)):
        return "a field is NaN or inf"
    if values[1] != int(values[1]) or not -1 <= values[1] <= 3:
        return f"occluded must be 0, 1, 2 or 3 (-1 for DontCare), got {values[1]:g}"
    if name != "DontCare" and min(values[7:10]) < 0:
        return f"negative box size (h w l = {' '.join(f'{v:g}' for v in values[7:10])})"
    return None


def format_labels(labels: Labels) -> str:
    lines = []
    for i in range(len(labels)):
        f = [labels.names[i], f"{labels.truncated[i]:.2f}", str(int(labels.occluded[i])), f"{labels.alpha[i]:.2f}"]
        f += [f"{v:.2f}" for v in labels.bbox[i]]
        f += [f"{v:.2f}" for v in labels.dimensions[i]]
        f += [f"{v:.2f}" for v in labels.location[i]]
        f.append(f"{labels.rotation_y[i]:.2f}")
        if labels.score is not None:
            f.append(f"{labels.score[i]:.4f}")
        lines.append(" ".join(f))
    return "".join(line + "\n" for line in lines)


def write_labels(path, labels: Labels) -> Path:
    # "-0.00" and "0.00" differ as bytes: normalise negative zeros first.
    return atomic_write_text(path, format_labels(labels).replace(" -0.00", " 0.00"))


# --------------------------------------------------------------------------- poses


def read_pose(path) -> np.ndarray:
    """(4, 4) float64 sensor-to-world pose (rows of the file: 4 x 4, or 3 x 4)."""
    path = _require(Path(path), "pose file")
    try:
        v = np.array([float(t) for t in _read_text(path).split()], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: non-numeric value in the pose") from None
    if v.size not in (12, 16):
        raise ValueError(f"{path}: a pose has 16 values (4x4) or 12 (3x4), got {v.size}")
    pose = np.eye(4)
    pose[: v.size // 4] = v.reshape(-1, 4)
    if not np.isfinite(pose).all():
        raise ValueError(f"{path}: the pose has non-finite values")
    if np.abs(pose[3] - [0, 0, 0, 1]).max() > ROTATION_TOLERANCE:
        raise ValueError(f"{path}: the last row of a 4x4 pose must be 0 0 0 1, got {pose[3]}")
    why = _rotation_error(pose[:3, :3])
    if why:
        raise ValueError(f"{path}: the pose's rotation is not a rotation ({why})")
    return pose


def write_pose(path, pose) -> Path:
    p = np.asarray(pose, dtype=np.float64)
    if p.shape != (4, 4):
        raise ValueError(f"a pose must be 4x4, got shape {p.shape}")
    return atomic_write_text(path, "".join(" ".join(f"{v:.12e}" for v in row) + "\n" for row in p))


# --------------------------------------------------------------------------- point labels


def read_point_labels(path) -> tuple[np.ndarray, np.ndarray]:
    """(class_id uint16 (N,), instance_id uint16 (N,)) of every point."""
    path = _require(Path(path), "point-label file")
    _whole_records(path, 4, "one uint32 per point")
    raw = np.fromfile(path, dtype="<u4")
    cls = (raw & 0xFFFF).astype(np.uint16)
    unknown = ~np.isin(cls, list(POINT_CLASSES))
    if unknown.any():
        i = int(np.flatnonzero(unknown)[0])
        raise ValueError(
            f"{path}: point {i} has class id {int(cls[i])}, not one of rote's point classes "
            f"({', '.join(map(str, POINT_CLASSES))})"
        )
    return cls, (raw >> 16).astype(np.uint16)


def write_point_labels(path, class_id, instance_id) -> Path:
    c = np.asarray(class_id)
    i = np.asarray(instance_id)
    if c.shape != i.shape or c.ndim != 1:
        raise ValueError(f"class and instance ids must be two (N,) arrays, got {c.shape} and {i.shape}")
    if c.size and (c.min() < 0 or c.max() > 0xFFFF or i.min() < 0 or i.max() > 0xFFFF):
        raise ValueError("class and instance ids must fit in 16 bits (0..65535)")
    packed = c.astype(np.uint32) | (i.astype(np.uint32) << 16)
    return atomic_write_bytes(path, packed.astype("<u4").tobytes())


# --------------------------------------------------------------------------- PP-scores

# The header numpy writes for a 1-D little-endian float32 array (what `rote ppscore` saves).
_NPY_F4_HEADER = re.compile(r"\{'descr': '<f4', 'fortran_order': False, 'shape': \((\d+),\), \}")


def _load_npy(path: Path, raw: bytes) -> np.ndarray:
    """The array of a .npy file's bytes; the common case (1-D float32,
    version 1 header) without numpy's slow header parser."""
    if raw[:8] == b"\x93NUMPY\x01\x00" and len(raw) >= 10:
        hlen = int.from_bytes(raw[8:10], "little")
        m = _NPY_F4_HEADER.fullmatch(raw[10 : 10 + hlen].decode("latin1").strip())
        if m and len(raw) - 10 - hlen == 4 * int(m.group(1)):
            return np.frombuffer(raw[10 + hlen :], "<f4")
    try:
        return np.load(io.BytesIO(raw), allow_pickle=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable .npy file ({type(exc).__name__}: {exc})") from None


def read_ppscore(path, num_points: int | None = None) -> np.ndarray:
    """The PP-scores of one scan (1-D float, one per point, each in [0, 1]);
    `num_points`: the scan's number of points, which the file must match."""
    path = _require(Path(path), "PP-score file")
    tau = _load_npy(path, path.read_bytes())
    if tau.ndim != 1 or tau.dtype.kind != "f":
        raise ValueError(f"{path}: PP-scores are a 1-D float array, got shape {tau.shape} of {tau.dtype}")
    if num_points is not None and len(tau) != num_points:
        raise ValueError(
            f"{path} has {len(tau)} PP-scores for a scan of {num_points} points; recompute them with `rote ppscore`"
        )
    bad = ~np.isfinite(tau)
    if bad.any():
        raise ValueError(
            f"{path} has {int(bad.sum())} non-finite PP-score(s) (NaN or inf), first at point "
            f"{int(np.flatnonzero(bad)[0])}; recompute them with `rote ppscore`"
        )
    out = (tau < 0) | (tau > 1)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise ValueError(f"{path}: PP-score {float(tau[i]):.3g} at point {i} is outside [0, 1]")
    return tau
