"""Box geometry: point-in-box tests, rotated and 3D IoU, non-maximum suppression.

LiDAR boxes are ``(x, y, z, dx, dy, dz, heading)`` rows: z is the box centre,
``dx`` runs along the heading, heading counter-clockwise from +x
(docs/method.md §0). Rectangles for :func:`rotated_iou_2d` are ``(cx, cy,
w, h, theta)`` with corners ``c + R(theta) (+-w/2, +-h/2)``, R the counter-clockwise
rotation in a y-up frame.

IoU is computed in double precision in the C++ core: each pair is recentred on
its mutual centre, the polygons are clipped on the boxes' own half-planes (so
parallel or touching edges and repeated vertices need no special case) and the
result is clamped to [0, 1]. Boxes with a zero extent have IoU 0 with
everything; negative extents and NaN/inf raise ValueError.
"""

from __future__ import annotations

import numpy as np

from rote import _core
from rote.utils.checks import as_count, as_points, as_real_array, as_threads

__all__ = ["box_corners", "points_in_boxes", "box_point_indices", "iou_bev", "iou_3d", "rotated_iou_2d", "nms"]


def _as_boxes(array, name: str, cols: int, extents: slice) -> np.ndarray:
    arr = as_real_array(array, name)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, cols)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"{name} must have shape (N, {cols}), got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        raise ValueError(f"{name} has non-finite values (NaN or inf), first at row {int(np.flatnonzero(~finite)[0])}")
    negative = (arr[:, extents] < 0).any(axis=1)
    if negative.any():
        raise ValueError(f"{name} has a negative size, first at row {int(np.flatnonzero(negative)[0])}")
    return arr


def as_lidar_boxes(boxes, name: str = "boxes") -> np.ndarray:
    """``boxes`` as a C-contiguous float64 (N, 7) array of LiDAR boxes, or ValueError."""
    return _as_boxes(boxes, name, 7, slice(3, 6))


def as_rects(rects, name: str = "rects") -> np.ndarray:
    """``rects`` as a C-contiguous float64 (N, 5) array of rectangles, or ValueError."""
    return _as_boxes(rects, name, 5, slice(2, 4))


def box_corners(boxes) -> np.ndarray:
    """(N, 7) LiDAR boxes -> (N, 8, 3) corners: the bottom face (z - dz/2)
    first, each face counter-clockwise from the front left (+x, +y)."""
    b = as_lidar_boxes(boxes)
    signs = (
        np.array([[1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1]])
        / 2
    )
    local = signs[None] * b[:, None, 3:6]
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + b[:, None, 0:3]


def points_in_boxes(points, boxes, *, num_threads: int | None = None) -> np.ndarray:
    """Index of the first box (in box order) containing each point, -1 for none.

    ``points``: (N, 3+) array (extra columns ignored, converted to float32).
    ``boxes``: (B, 7) LiDAR boxes. A point is inside a box iff
    ``|z - cz| <= dz/2`` and, in the box's own axes, ``|lx| < dx/2`` and
    ``|ly| < dy/2`` (docs/method.md §3.1). Returns int32 (N,).
    """
    pts = as_points(points)
    b = as_lidar_boxes(boxes)
    return _core.points_in_boxes(pts, b, as_threads(num_threads))


def box_point_indices(points, boxes, *, num_threads: int | None = None) -> list[np.ndarray]:
    """The points inside each box: a list of B int64 arrays of ascending point
    indices. Overlapping boxes share points (unlike :func:`points_in_boxes`)."""
    pts = as_points(points)
    b = as_lidar_boxes(boxes)
    offsets, indices = _core.box_point_indices(pts, b, as_threads(num_threads))
    return [indices[offsets[k] : offsets[k + 1]] for k in range(len(b))]


def iou_bev(a, b, *, num_threads: int | None = None) -> np.ndarray:
    """Bird's-eye-view IoU of LiDAR boxes: float64 (A, B)."""
    return _core.box_iou(as_lidar_boxes(a, "a"), as_lidar_boxes(b, "b"), False, as_threads(num_threads))


def iou_3d(a, b, *, num_threads: int | None = None) -> np.ndarray:
    """3D IoU of LiDAR boxes (BEV intersection times vertical overlap over the
    union of volumes): float64 (A, B)."""
    return _core.box_iou(as_lidar_boxes(a, "a"), as_lidar_boxes(b, "b"), True, as_threads(num_threads))


def rotated_iou_2d(a, b, *, num_threads: int | None = None) -> np.ndarray:
    """IoU of rotated rectangles ``(cx, cy, w, h, theta)``: float64 (A, B)."""
    return _core.rotated_iou_2d(as_rects(a, "a"), as_rects(b, "b"), as_threads(num_threads))


def nms(
    boxes, scores, iou_threshold, *, mode: str = "bev", max_keep: int | None = None, num_threads: int | None = None
) -> np.ndarray:
    """Greedy non-maximum suppression of LiDAR boxes.

    Boxes are visited by descending score (equal scores: lower index first);
    a box is kept unless its IoU (``mode`` "bev" or "3d") with an already kept
    box is greater than ``iou_threshold``. Returns the kept indices (int64),
    highest score first. ``max_keep``: stop after that many (the same as
    the first ``max_keep`` of the full result, and faster).
    """
    if mode not in ("bev", "3d"):
        raise ValueError(f"mode must be 'bev' or '3d', got {mode!r}")
    b = as_lidar_boxes(boxes)
    try:
        s = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("scores must be a 1-D array of numbers") from None
    if s.ndim != 1 or s.shape[0] != b.shape[0]:
        raise ValueError(f"scores must have shape ({b.shape[0]},), one per box, got {s.shape}")
    if not np.isfinite(s).all():
        raise ValueError("scores have non-finite values (NaN or inf)")
    try:
        thr = float(iou_threshold)
    except (TypeError, ValueError):
        raise ValueError(f"iou_threshold must be a number, got {iou_threshold!r}") from None
    if not (0.0 <= thr <= 1.0):
        raise ValueError(f"iou_threshold must be in [0, 1], got {iou_threshold!r}")
    k = -1 if max_keep is None else as_count(max_keep, "max_keep", minimum=0)
    return _core.nms(b, np.ascontiguousarray(s), thr, mode == "3d", as_threads(num_threads), k)
