"""PP-scores (persistency prior, docs/method.md §2) and multi-traversal aggregation."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rote import _core
from rote.utils.checks import as_points, as_pose, as_radius, as_threads


def _as_traversals(traversals) -> list[np.ndarray]:
    if isinstance(traversals, np.ndarray) or not isinstance(traversals, Sequence):
        raise ValueError(
            "traversals must be a sequence (list or tuple) of (M_t, 3+) arrays, one per traversal, "
            f"or a rote.TraversalIndex; got {type(traversals).__name__}"
        )
    if len(traversals) < 2:
        raise ValueError(f"PP-scores need at least 2 traversals (the score divides by log T), got {len(traversals)}")
    return [as_points(t, f"traversals[{i}]") for i, t in enumerate(traversals)]


class TraversalIndex:
    """Neighbour index over T traversals of one location, built once and
    queried by every scan of that location.

    ``counts(points)`` gives the (N, T) int32 neighbour counts within
    ``radius`` (strict), ``ppscore(points)`` the (N,) float32 PP-scores.
    Empty traversals are allowed (their counts are 0).
    """

    def __init__(self, traversals, radius: float = 0.3, *, num_threads: int | None = None):
        clouds = _as_traversals(traversals)
        self._index = _core.TraversalIndex(clouds, as_radius(radius), as_threads(num_threads))

    @property
    def num_traversals(self) -> int:
        return self._index.num_traversals

    @property
    def radius(self) -> float:
        return self._index.radius

    @property
    def memory_bytes(self) -> int:
        """Bytes held by the index (its float32 copy of the points included)."""
        return self._index.memory_bytes

    def counts(self, points, *, traversals=None, num_threads: int | None = None) -> np.ndarray:
        """(N, T) int32 counts; with `traversals` (indices), only those
        columns are counted and the others are 0 (a scan's own traversal,
        which its PP-score leaves out, then costs nothing)."""
        wanted = None if traversals is None else _traversal_indices(traversals, self.num_traversals)
        return self._index.counts(as_points(points), as_threads(num_threads), wanted)

    def ppscore(self, points, *, num_threads: int | None = None) -> np.ndarray:
        return self._index.ppscore(as_points(points), as_threads(num_threads))

    def __repr__(self) -> str:
        return (
            f"TraversalIndex(num_traversals={self.num_traversals}, radius={self.radius}, "
            f"points={self._index.num_points})"
        )


def compute_ppscore(points, traversals, radius: float = 0.3, *, num_threads: int | None = None) -> np.ndarray:
    """PP-score of every point of a scan against T >= 2 traversals.

    ``points``: (N, 3+) float32/float64 (extra columns ignored).
    ``traversals``: a sequence of (M_t, 3+) arrays in the same frame as
    ``points``, or a :class:`TraversalIndex` (reused across scans).
    Returns float32 (N,) in [0, 1]: 1 for a neighbourhood equally occupied in
    every traversal (persistent background), 0 for one occupied in a single
    traversal or in none.
    """
    if isinstance(traversals, TraversalIndex):
        return traversals.ppscore(points, num_threads=num_threads)
    query = as_points(points)
    index = TraversalIndex(traversals, radius, num_threads=num_threads)
    return index.ppscore(query, num_threads=num_threads)


def _traversal_indices(traversals, num_traversals: int) -> list:
    idx = np.asarray(traversals)
    if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
        raise ValueError(f"traversals must be a 1-D sequence of integer indices, got {traversals!r}")
    bad = idx[(idx < 0) | (idx >= num_traversals)]
    if bad.size:
        raise ValueError(
            f"traversal {int(bad[0])} is not one of the index's {num_traversals} (0 to {num_traversals - 1})"
        )
    return [int(i) for i in idx]


def entropy_score(counts) -> np.ndarray:
    """PP-scores from an (N, T) matrix of per-traversal counts."""
    c = np.asarray(counts)
    if c.ndim != 2 or c.shape[1] < 2:
        raise ValueError(f"counts must be (N, T) with T >= 2, got shape {c.shape}")
    if not (np.issubdtype(c.dtype, np.integer) or np.issubdtype(c.dtype, np.floating)):
        raise ValueError(f"counts must be integers, got dtype {c.dtype}")
    if c.size and (not np.isfinite(c).all() or (c != np.round(c)).any()):
        raise ValueError("counts must be whole numbers")
    if c.size and (c < 0).any():
        raise ValueError("counts must be non-negative")
    if c.size and c.max() > np.iinfo(np.int32).max:
        raise ValueError(f"counts above {np.iinfo(np.int32).max} are not supported")
    return _core.entropy_score(np.ascontiguousarray(c, dtype=np.int32))


def aggregate_traversal(
    frames, poses, reference_pose, *, max_range=None, ego_box=None, voxel_size=None, num_threads: int | None = None
) -> np.ndarray:
    """Bring the frames of one traversal into a reference frame and concatenate them.

    ``frames``: sequence of (M_i, 3+) clouds, each in its own sensor frame.
    ``poses``: (F, 4, 4) sensor-to-world poses, one per frame.
    ``reference_pose``: (4, 4) sensor-to-world pose of the frame to express
    the result in (usually the scan being scored).
    ``max_range``: keep points within this horizontal distance of the
    reference origin. ``ego_box``: remove each frame's own-vehicle returns,
    ``|x| < hx and |y| < hy`` in its sensor frame; a number h means (h, h).
    ``voxel_size``: replace the points of each voxel by their centroid.
    Returns (M, 3) float32.
    """
    if isinstance(frames, np.ndarray) or not isinstance(frames, Sequence):
        raise ValueError("frames must be a sequence of (M_i, 3+) arrays")
    clouds = [as_points(f, f"frames[{i}]") for i, f in enumerate(frames)]
    pose_arr = np.asarray(poses, dtype=np.float64)
    if pose_arr.shape != (len(clouds), 4, 4):
        raise ValueError(f"poses must have shape ({len(clouds)}, 4, 4), one per frame, got {pose_arr.shape}")
    if not np.isfinite(pose_arr).all():
        raise ValueError("poses have non-finite values")
    ref = as_pose(reference_pose, "reference_pose")
    rng = 0.0 if max_range is None else as_radius(max_range, "max_range")
    if ego_box is None:
        ego = (0.0, 0.0)
    else:
        e = np.atleast_1d(np.asarray(ego_box, dtype=np.float64))
        if e.shape == (1,):
            e = np.repeat(e, 2)
        if e.shape != (2,) or not np.isfinite(e).all() or (e <= 0).any():
            raise ValueError(f"ego_box must be a positive number or a pair (hx, hy), got {ego_box!r}")
        ego = (float(e[0]), float(e[1]))
    vox = 0.0 if voxel_size is None else as_radius(voxel_size, "voxel_size")
    return _core.aggregate_traversal(
        clouds, np.ascontiguousarray(pose_arr), ref, rng, ego, vox, as_threads(num_threads)
    )
