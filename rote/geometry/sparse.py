"""Voxelization and sparse 3D convolution (spconv-style) for voxel-based detectors.

Voxelization (:func:`voxelize`, :func:`mean_voxel_features`) and the rule
books of the sparse convolutions run in the C++ core; the convolutions
themselves are gather - matrix multiply - scatter-add in torch, so autograd
works on CPU and GPU and nothing depends on spconv.

Conventions (those of OpenPCDet / spconv):

* Voxel coordinates are (z, y, x); sparse sites are int32 rows
  (batch, z, y, x) of a :class:`SparseTensor` whose ``spatial_shape`` is
  (dz, dy, dx).
* Kernel sizes, strides and paddings are an int or a (z, y, x) triple.
* Weights have shape (kz * ky * kx, in_channels, out_channels); offset
  k = (iz * ky + iy) * kx + ix holds the matrix that dense
  ``conv3d``'s ``weight[:, :, iz, iy, ix].T`` would hold.

Layers:

* :class:`SubMConv3d`: output sites = input sites; equals a dense stride-1
  conv3d with padding k // 2 evaluated at the active sites (odd kernels only).
* :class:`SparseConv3d`: a strided sparse conv; output sites are all output
  cells reached by an active input, in increasing (batch, z, y, x) order, and
  equal the dense conv3d there (the dense output is zero elsewhere).
* :class:`SparseInverseConv3d`: the transpose of the :class:`SparseConv3d`
  that shares its ``indice_key``; its output sites are that layer's input
  sites, where it equals dense ``conv_transpose3d``.

Rule books are cached in ``SparseTensor.rules``, a dict shared by every
tensor derived from one input, under each layer's ``indice_key``: layers with
the same key reuse the rule book (checked to be for the same sites and
kernel, else ValueError). Rule books are built on the CPU from the indices,
so a GPU forward pays one device-to-host copy of the indices per new key.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from rote import _core
from rote.utils.checks import as_count, as_points, as_threads

__all__ = [
    "Voxels",
    "voxelize",
    "voxel_grid_shape",
    "mean_voxel_features",
    "SparseTensor",
    "SubMConv3d",
    "SparseConv3d",
    "SparseInverseConv3d",
]


# ----------------------------------------------------------------- inputs


def _as_int(value, name: str, *, minimum: int) -> int:
    return as_count(value, name, minimum)


def _triple(value, name: str, *, minimum: int) -> tuple[int, int, int]:
    if isinstance(value, (tuple, list)):
        if len(value) != 3:
            raise ValueError(f"{name} must be an int or 3 ints (z, y, x), got {value!r}")
        return tuple(_as_int(v, name, minimum=minimum) for v in value)
    v = _as_int(value, name, minimum=minimum)
    return (v, v, v)


def _floats(value, name: str, count: int) -> tuple[float, ...]:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {count} numbers, got {value!r}") from None
    if arr.size != count:
        raise ValueError(f"{name} must be {count} numbers, got {arr.size}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    return tuple(float(v) for v in arr)


def _grid(voxel_size, point_range) -> tuple[tuple[float, ...], tuple[float, ...]]:
    size = _floats(voxel_size, "voxel_size", 3)
    if min(size) <= 0:
        raise ValueError(f"voxel_size must be positive, got {size}")
    rng = _floats(point_range, "point_range", 6)
    if not all(rng[a + 3] > rng[a] for a in range(3)):
        raise ValueError(f"point_range must be (x0, y0, z0, x1, y1, z1) with x1 > x0 etc., got {rng}")
    return size, rng


def _to_numpy(x, dtype, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"{name} must hold numbers, got dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=dtype)


# ----------------------------------------------------------- voxelization


class Voxels(NamedTuple):
    """Output of :func:`voxelize` (CPU torch tensors)."""

    features: torch.Tensor  # (M, max_points_per_voxel, C) float32, zero-padded
    coords: torch.Tensor  # (M, 3) int32, (z, y, x)
    num_points: torch.Tensor  # (M,) int32


def voxel_grid_shape(voxel_size, point_range) -> tuple[int, int, int]:
    """Voxels per axis in (z, y, x) order: round((x1 - x0) / vx) etc."""
    size, rng = _grid(voxel_size, point_range)
    nx, ny, nz = _core.voxel_grid_shape(size, rng)
    return (int(nz), int(ny), int(nx))


def voxelize(
    points, voxel_size, point_range, *, max_points_per_voxel: int, max_voxels: int, num_threads=None
) -> Voxels:
    """Group points (N, 3+) into voxels; returns :class:`Voxels` of CPU tensors.

    ``voxel_size`` is (vx, vy, vz) and ``point_range`` (x0, y0, z0, x1, y1,
    z1). A point lies in voxel floor((p - lo) / size) when that is inside the
    grid of :func:`voxel_grid_shape`; other points are dropped. Voxels come in
    the order in which their first point appears; points arriving when their
    voxel is full, or whose voxel would be voxel number ``max_voxels + 1``,
    are dropped. Every column of the points (x, y, z, intensity, ...) is kept.
    ``points`` may be a numpy array or a tensor on any device. Non-finite
    coordinates and bad sizes raise ValueError.
    """
    if isinstance(points, torch.Tensor):
        points = points.detach().cpu().numpy()
    pts = as_points(points)
    size, rng = _grid(voxel_size, point_range)
    max_points = _as_int(max_points_per_voxel, "max_points_per_voxel", minimum=1)
    max_vox = _as_int(max_voxels, "max_voxels", minimum=1)
    if max_vox > 2**31 - 1:
        raise ValueError(f"max_voxels must be below 2^31, got {max_vox}")
    features, coords, num_points = _core.voxelize(pts, size, rng, max_points, max_vox, as_threads(num_threads))
    return Voxels(torch.from_numpy(features), torch.from_numpy(coords), torch.from_numpy(num_points))


def mean_voxel_features(features, num_points, *, num_threads=None) -> torch.Tensor:
    """The mean VFE: mean of each voxel's first ``num_points`` rows, (M, C) float32.

    Inputs are the ``features`` (M, P, C) and ``num_points`` (M,) of
    :func:`voxelize` (tensors on any device or numpy arrays); the result is a
    tensor on the features' device (a voxel without points gives zeros).
    """
    device = features.device if isinstance(features, torch.Tensor) else torch.device("cpu")
    feats = _to_numpy(features, np.float32, "features")
    counts_in = _to_numpy(num_points, np.int64, "num_points")
    if feats.ndim != 3:
        raise ValueError(f"features must have shape (M, max_points, C), got {feats.shape}")
    if counts_in.shape != (feats.shape[0],):
        raise ValueError(f"num_points must have shape ({feats.shape[0]},), got {counts_in.shape}")
    if counts_in.size and (counts_in.min() < 0 or counts_in.max() > feats.shape[1]):
        raise ValueError(f"num_points must be in [0, {feats.shape[1]}]")
    mean = _core.mean_voxel_features(feats, counts_in.astype(np.int32), as_threads(num_threads))
    return torch.from_numpy(mean).to(device)


# ---------------------------------------------------------- sparse tensors


class SparseTensor:
    """Features (M, C) at active sites ``indices`` (M, 4) = (batch, z, y, x).

    ``spatial_shape`` is (dz, dy, dx). Indices are stored as int32 on the
    features' device. Sites must be distinct and inside the grid (checked;
    ValueError otherwise). ``rules`` is the rule-book cache shared with every
    tensor produced from this one by the sparse layers.
    """

    def __init__(self, features: torch.Tensor, indices, spatial_shape, batch_size: int, *, rules: dict | None = None):
        if not isinstance(features, torch.Tensor) or features.ndim != 2:
            raise ValueError("features must be a (M, C) tensor")
        if not features.is_floating_point():
            raise ValueError(f"features must be floating point, got {features.dtype}")
        indices = torch.as_tensor(indices)
        if indices.ndim != 2 or indices.shape[1] != 4 or indices.shape[0] != features.shape[0]:
            raise ValueError(
                f"indices must have shape ({features.shape[0]}, 4) (batch, z, y, x), got {tuple(indices.shape)}"
            )
        if indices.dtype.is_floating_point or indices.dtype == torch.bool or indices.is_complex():
            raise ValueError(f"indices must be integers, got {indices.dtype}")
        self.spatial_shape = _triple(spatial_shape, "spatial_shape", minimum=1)
        self.batch_size = _as_int(batch_size, "batch_size", minimum=1)
        if indices.shape[0]:
            lo = indices.min(dim=0).values.tolist()
            hi = indices.max(dim=0).values.tolist()
            limits = (self.batch_size, *self.spatial_shape)
            for a, name in enumerate(("batch", "z", "y", "x")):
                if lo[a] < 0 or hi[a] >= limits[a]:
                    raise ValueError(f"indices column {name} must be in [0, {limits[a]}), got [{lo[a]}, {hi[a]}]")
            keys = _linear_keys(indices.to(torch.int64), self.spatial_shape)
            if torch.unique(keys).numel() != keys.numel():
                raise ValueError("indices hold the same site more than once")
        self.features = features
        self.indices = indices.to(device=features.device, dtype=torch.int32).contiguous()
        self.rules = {} if rules is None else rules

    @classmethod
    def _trusted(cls, features, indices, spatial_shape, batch_size, rules) -> SparseTensor:
        # Layer outputs: sites come from a rule book and are valid by construction.
        out = cls.__new__(cls)
        out.features, out.indices = features, indices
        out.spatial_shape, out.batch_size, out.rules = tuple(spatial_shape), batch_size, rules
        return out

    def replace_feature(self, features: torch.Tensor) -> SparseTensor:
        """The same sites (and rule cache) with new features (M, C')."""
        if not isinstance(features, torch.Tensor) or features.ndim != 2 or features.shape[0] != self.indices.shape[0]:
            raise ValueError(f"features must have shape ({self.indices.shape[0]}, C)")
        return SparseTensor._trusted(features, self.indices, self.spatial_shape, self.batch_size, self.rules)

    def to_dense(self) -> torch.Tensor:
        """Dense (batch, C, dz, dy, dx) tensor, zeros at inactive sites (differentiable)."""
        m, c = self.features.shape
        dense = self.features.new_zeros((self.batch_size, *self.spatial_shape, c))
        idx = self.indices.to(torch.int64)
        dense = dense.index_put((idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]), self.features)
        return dense.permute(0, 4, 1, 2, 3).contiguous()

    def __repr__(self) -> str:
        return (
            f"SparseTensor(sites={self.indices.shape[0]}, channels={self.features.shape[1]}, "
            f"spatial_shape={self.spatial_shape}, batch_size={self.batch_size})"
        )


def _linear_keys(idx: torch.Tensor, shape) -> torch.Tensor:
    dz, dy, dx = shape
    return ((idx[:, 0] * dz + idx[:, 1]) * dy + idx[:, 2]) * dx + idx[:, 3]


class _Rules(NamedTuple):
    kind: str  # "subm" or "conv"
    kernel: tuple[int, int, int]
    stride: tuple[int, int, int]
    padding: tuple[int, int, int]
    in_indices: torch.Tensor
    in_shape: tuple[int, int, int]
    out_indices: torch.Tensor
    out_shape: tuple[int, int, int]
    offsets: list[int]  # kernel volume + 1
    in_rows: torch.Tensor  # int64, on the features' device
    out_rows: torch.Tensor


def _same_sites(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a is b or (a.shape == b.shape and bool(torch.equal(a, b.to(a.device))))


def _sites_numpy(x: SparseTensor) -> np.ndarray:
    return np.ascontiguousarray(x.indices.detach().cpu().numpy(), dtype=np.int32)


def _subm_rules(x: SparseTensor, kernel) -> _Rules:
    offsets, in_rows, out_rows = _core.sparse_submanifold_rules(_sites_numpy(x), x.batch_size, x.spatial_shape, kernel)
    dev = x.features.device
    return _Rules(
        "subm", kernel, (1, 1, 1), tuple(k // 2 for k in kernel), x.indices, x.spatial_shape, x.indices,
        x.spatial_shape, offsets.tolist(), torch.from_numpy(in_rows).to(dev, torch.int64),
        torch.from_numpy(out_rows).to(dev, torch.int64),
    )  # fmt: skip


def _strided_rules(x: SparseTensor, kernel, stride, padding) -> _Rules:
    out_indices, out_shape, (offsets, in_rows, out_rows) = _core.sparse_strided_rules(
        _sites_numpy(x), x.batch_size, x.spatial_shape, kernel, stride, padding
    )
    dev = x.features.device
    return _Rules(
        "conv", kernel, stride, padding, x.indices, x.spatial_shape, torch.from_numpy(out_indices).to(dev),
        tuple(int(v) for v in out_shape), offsets.tolist(), torch.from_numpy(in_rows).to(dev, torch.int64),
        torch.from_numpy(out_rows).to(dev, torch.int64),
    )  # fmt: skip


def _apply(features, weight, bias, offsets, in_rows, out_rows, num_out: int) -> torch.Tensor:
    """out[out_rows[j]] += features[in_rows[j]] @ weight[k] for the pairs j of each offset k."""
    out = features.new_zeros((num_out, weight.shape[2]))
    for k in range(weight.shape[0]):
        a, b = offsets[k], offsets[k + 1]
        if a == b:
            continue
        out.index_add_(0, out_rows[a:b], features.index_select(0, in_rows[a:b]) @ weight[k])
    if bias is not None:
        out = out + bias
    return out


class _SparseConvBase(nn.Module):
    def __init__(self, in_channels, out_channels, kernel_size, *, bias: bool, indice_key):
        super().__init__()
        self.in_channels = _as_int(in_channels, "in_channels", minimum=1)
        self.out_channels = _as_int(out_channels, "out_channels", minimum=1)
        self.kernel_size = _triple(kernel_size, "kernel_size", minimum=1)
        if indice_key is not None and not isinstance(indice_key, str):
            raise ValueError(f"indice_key must be a string or None, got {indice_key!r}")
        self.indice_key = indice_key
        volume = math.prod(self.kernel_size)
        self.weight = nn.Parameter(torch.empty(volume, self.in_channels, self.out_channels))
        self.bias = nn.Parameter(torch.empty(self.out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # torch.nn.Conv3d's default: uniform in +-1 / sqrt(fan_in).
        bound = 1.0 / math.sqrt(self.in_channels * self.weight.shape[0])
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _check_input(self, x) -> None:
        if not isinstance(x, SparseTensor):
            raise ValueError(f"{type(self).__name__} expects a SparseTensor, got {type(x).__name__}")
        if x.features.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__}: expected {self.in_channels} channels, got {x.features.shape[1]}")
        if x.features.dtype != self.weight.dtype:
            raise ValueError(f"features are {x.features.dtype} but the weights are {self.weight.dtype}")

    def _cached(self, x: SparseTensor, build, matches):
        if self.indice_key is None:
            return build()
        entry = x.rules.get(self.indice_key)
        if entry is None:
            entry = build()
            x.rules[self.indice_key] = entry
        elif not matches(entry):
            raise ValueError(
                f"indice_key {self.indice_key!r} is cached for other sites or another kernel/stride/padding"
            )
        return entry

    def _run(self, x: SparseTensor, r: _Rules, in_rows, out_rows, out_indices, out_shape) -> SparseTensor:
        dev = x.features.device
        feats = _apply(
            x.features, self.weight, self.bias, r.offsets, in_rows.to(dev), out_rows.to(dev), out_indices.shape[0]
        )
        return SparseTensor._trusted(feats, out_indices.to(dev), out_shape, x.batch_size, x.rules)

    def extra_repr(self) -> str:
        k = f"kernel_size={self.kernel_size}, indice_key={self.indice_key!r}"
        return f"{self.in_channels}, {self.out_channels}, {k}"


class SubMConv3d(_SparseConvBase):
    """Submanifold sparse conv: output sites = input sites, stride 1, padding k // 2."""

    def __init__(self, in_channels, out_channels, kernel_size, *, bias: bool = True, indice_key: str | None = None):
        super().__init__(in_channels, out_channels, kernel_size, bias=bias, indice_key=indice_key)
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"SubMConv3d needs odd kernel sizes, got {self.kernel_size}")

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check_input(x)
        r = self._cached(
            x,
            lambda: _subm_rules(x, self.kernel_size),
            lambda e: e.kind == "subm" and e.kernel == self.kernel_size and e.in_shape == x.spatial_shape
            and _same_sites(e.in_indices, x.indices),
        )  # fmt: skip
        return self._run(x, r, r.in_rows, r.out_rows, x.indices, x.spatial_shape)


class SparseConv3d(_SparseConvBase):
    """Strided (regular) sparse conv, as dense conv3d(stride, padding) at the reached sites."""

    def __init__(
        self, in_channels, out_channels, kernel_size, stride=1, padding=0, *, bias: bool = True,
        indice_key: str | None = None,
    ):  # fmt: skip
        super().__init__(in_channels, out_channels, kernel_size, bias=bias, indice_key=indice_key)
        self.stride = _triple(stride, "stride", minimum=1)
        self.padding = _triple(padding, "padding", minimum=0)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check_input(x)
        r = self._cached(
            x,
            lambda: _strided_rules(x, self.kernel_size, self.stride, self.padding),
            lambda e: e.kind == "conv"
            and (e.kernel, e.stride, e.padding) == (self.kernel_size, self.stride, self.padding)
            and e.in_shape == x.spatial_shape and _same_sites(e.in_indices, x.indices),
        )  # fmt: skip
        return self._run(x, r, r.in_rows, r.out_rows, r.out_indices, r.out_shape)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", stride={self.stride}, padding={self.padding}"


class SparseInverseConv3d(_SparseConvBase):
    """Transpose of the SparseConv3d with the same ``indice_key`` (which must have run on this input's ancestor).

    Its rule book is that layer's with input and output rows swapped; the
    output lies on that layer's input sites and equals dense
    conv_transpose3d(stride, padding) there.
    """

    def __init__(self, in_channels, out_channels, kernel_size, *, indice_key: str, bias: bool = True):
        if not isinstance(indice_key, str):
            raise ValueError("SparseInverseConv3d needs the indice_key of a SparseConv3d")
        super().__init__(in_channels, out_channels, kernel_size, bias=bias, indice_key=indice_key)

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check_input(x)
        r = x.rules.get(self.indice_key)
        if r is None or r.kind != "conv":
            raise ValueError(f"indice_key {self.indice_key!r} names no SparseConv3d rule book of this tensor's history")
        if r.kernel != self.kernel_size:
            raise ValueError(f"kernel_size {self.kernel_size} differs from the SparseConv3d's {r.kernel}")
        if r.out_shape != x.spatial_shape or not _same_sites(r.out_indices, x.indices):
            raise ValueError("input sites differ from the output sites of the SparseConv3d with this indice_key")
        return self._run(x, r, r.out_rows, r.in_rows, r.in_indices, r.in_shape)
