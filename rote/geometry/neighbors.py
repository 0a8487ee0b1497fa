"""Neighbour search over float32 clouds (C++ core, OpenMP).

* :class:`RadiusGrid` -- a uniform voxel-hash grid sized to one fixed radius:
  the fast path for fixed-radius counts and searches (PP-scores).
* :class:`KDTree` -- variable radii (one per query) and k-nearest queries.

Both test distances strictly (``|p - q| < r``), in double precision from the
float32 coordinates, and return results in the caller's query order.
"""

from __future__ import annotations

import numpy as np

from rote import _core
from rote.utils.checks import as_points, as_radius, as_threads


def _split(offsets: np.ndarray, indices: np.ndarray) -> list[np.ndarray]:
    return np.split(indices, offsets[1:-1]) if len(offsets) > 1 else []


class RadiusGrid:
    """Fixed-radius neighbour index. ``keep_indices=False`` saves 4 bytes per
    point when only counts are needed."""

    def __init__(self, points, radius: float, *, keep_indices: bool = True, num_threads: int | None = None):
        self._grid = _core.RadiusGrid(as_points(points), as_radius(radius), bool(keep_indices), as_threads(num_threads))
        self._keep_indices = bool(keep_indices)

    @property
    def radius(self) -> float:
        return self._grid.radius

    def __len__(self) -> int:
        return self._grid.size

    @property
    def memory_bytes(self) -> int:
        return self._grid.memory_bytes

    def count(self, queries, *, num_threads: int | None = None) -> np.ndarray:
        """int32 (N,): points strictly within the radius of each query."""
        return self._grid.count(as_points(queries, "queries"), as_threads(num_threads))

    def search(self, queries, *, num_threads: int | None = None, flat: bool = False):
        """Indices of the points within the radius of each query, ascending.

        Returns a list of int64 arrays, or with ``flat=True`` the CSR pair
        ``(offsets, indices)`` (query i owns ``indices[offsets[i]:offsets[i+1]]``).
        """
        if not self._keep_indices:
            raise ValueError("this RadiusGrid was built with keep_indices=False; search() needs indices")
        offsets, indices = self._grid.search(as_points(queries, "queries"), as_threads(num_threads))
        return (offsets, indices) if flat else _split(offsets, indices)


class KDTree:
    """KD-tree for variable-radius and k-nearest-neighbour queries."""

    def __init__(self, points, *, leaf_size: int = 16, num_threads: int | None = None):
        if int(leaf_size) < 1:
            raise ValueError(f"leaf_size must be at least 1, got {leaf_size}")
        self._tree = _core.KDTree(as_points(points), int(leaf_size), as_threads(num_threads))

    def __len__(self) -> int:
        return self._tree.size

    @property
    def memory_bytes(self) -> int:
        return self._tree.memory_bytes

    @staticmethod
    def _radii(radius, n: int) -> np.ndarray:
        r = np.atleast_1d(np.asarray(radius, dtype=np.float64))
        if r.ndim != 1 or (r.shape[0] not in (1, n)):
            raise ValueError(f"radius must be a number or one per query ({n}), got shape {r.shape}")
        if not np.isfinite(r).all() or (r < 0).any():
            raise ValueError("radius must be finite and non-negative")
        return np.ascontiguousarray(r)

    def count_radius(self, queries, radius, *, num_threads: int | None = None) -> np.ndarray:
        q = as_points(queries, "queries")
        return self._tree.count_radius(q, self._radii(radius, len(q)), as_threads(num_threads))

    def search_radius(self, queries, radius, *, num_threads: int | None = None, flat: bool = False):
        q = as_points(queries, "queries")
        offsets, indices = self._tree.search_radius(q, self._radii(radius, len(q)), as_threads(num_threads))
        return (offsets, indices) if flat else _split(offsets, indices)

    def knn(self, queries, k: int, *, num_threads: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(indices int64 (N, k), distances float64 (N, k)), nearest first;
        padded with -1 / inf when the tree has fewer than k points."""
        if isinstance(k, bool) or int(k) != k or k < 1:
            raise ValueError(f"k must be a positive integer, got {k!r}")
        return self._tree.knn(as_points(queries, "queries"), int(k), as_threads(num_threads))
