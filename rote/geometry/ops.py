"""Index operations of point-based detectors (PointNet++, PointRCNN) on torch tensors.

Furthest point sampling, ball query, three nearest neighbours, RoI point
pooling indices and bird's-eye-view NMS. They return indices (and, for
:func:`three_nn`, distances); gathering features and everything
differentiable happens in torch, e.g. ``torch.gather`` or advanced indexing
with the returned int64 indices.

Computation happens in the C++ core (OpenMP, released GIL):

* CPU tensors that are already float32 and contiguous are passed to the core
  without a copy; float64 coordinates are converted to float32.
* CUDA (or other device) tensors are copied to the CPU, computed there, and
  the results are moved back to the input's device. GPU users therefore pay a
  device-to-host transfer of the coordinates and a host-to-device transfer of
  the indices on every call, and the call synchronises the device.

Distances are computed in double precision from the float32 coordinates (the
convention of the rest of rote), so every result is exactly reproducible by a
float64 reference. Bad input (wrong shapes or dtypes, NaN/inf, empty clouds,
out-of-range sizes) raises ValueError.
"""

from __future__ import annotations

import operator

import numpy as np
import torch

from rote import _core
from rote.geometry.boxes import as_lidar_boxes
from rote.geometry.boxes import nms as _boxes_nms
from rote.utils.checks import as_count, as_radius, as_threads

__all__ = [
    "furthest_point_sample",
    "ball_query",
    "three_nn",
    "three_interpolate_weights",
    "roi_pool_indices",
    "nms",
]

_FLOAT_DTYPES = (torch.float32, torch.float64)


def _as_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    try:
        return torch.as_tensor(np.asarray(x))
    except Exception as exc:  # ragged lists, strings, ...
        raise ValueError(f"{name} could not be converted to a tensor: {exc}") from None


def _as_cloud(x, name: str) -> tuple[np.ndarray, torch.device, bool]:
    """``x`` as a C-contiguous float32 (B, N, 3) numpy array (a view of a CPU
    float32 contiguous tensor), its device, and whether it came unbatched."""
    t = _as_tensor(x, name)
    if t.dtype not in _FLOAT_DTYPES:
        raise ValueError(f"{name} must be a float32 or float64 tensor, got {t.dtype}")
    unbatched = t.dim() == 2
    if t.dim() not in (2, 3) or t.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, N, 3) or (N, 3), got {tuple(t.shape)}")
    if unbatched:
        t = t.unsqueeze(0)
    if t.shape[0] == 0 or t.shape[1] == 0:
        raise ValueError(f"{name} is empty (shape {tuple(t.shape)})")
    device = t.device
    converted = t.dtype != torch.float32
    arr = t.detach().to(device="cpu", dtype=torch.float32).contiguous().numpy()
    # The core rejects NaN/inf itself (without a second pass here); float64
    # values beyond float32's range turn into inf, which deserves its own message.
    if converted:
        finite = np.isfinite(arr).all(axis=-1)
        if not finite.all():
            b, i = (int(v) for v in np.argwhere(~finite)[0])
            raise ValueError(
                f"{name} has non-finite coordinates (NaN, inf, or beyond the float32 range), first at [{b}, {i}]"
            )
    return arr, device, unbatched


def _as_count(value, name: str, minimum: int = 1) -> int:
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.dtype.is_floating_point:
        value = value.item()
    return as_count(value, name, minimum)


def _same_batching(a: bool, b: bool, names: str) -> None:
    if a != b:
        raise ValueError(f"{names} must both be batched (B, N, 3) or both unbatched (N, 3)")


def _result(array: np.ndarray, device: torch.device, unbatched: bool) -> torch.Tensor:
    t = torch.from_numpy(array)
    if unbatched:
        t = t[0]
    return t.to(device) if device.type != "cpu" else t


def furthest_point_sample(xyz, npoint, *, num_threads: int | None = None) -> torch.Tensor:
    """Furthest point sampling (PointNet++ semantics).

    ``xyz``: (B, N, 3) or (N, 3) float tensor. Starts at index 0, then
    repeatedly takes the point whose squared Euclidean distance to the chosen
    set is largest; ties go to the lowest index. Chosen points are at distance
    0 from the set, so when fewer than ``npoint`` distinct locations exist the
    remaining picks are the lowest-index points at distance 0 (index 0 once
    every location is taken): with ``npoint == N`` the result is a
    permutation only if all points are distinct.

    Returns int64 (B, npoint), or (npoint,) for unbatched input, on the
    input's device. Raises ValueError unless 1 <= npoint <= N.
    """
    pts, device, unbatched = _as_cloud(xyz, "xyz")
    n = _as_count(npoint, "npoint")
    if n > pts.shape[1]:
        raise ValueError(f"npoint ({n}) is larger than the number of points N ({pts.shape[1]})")
    out = _core.furthest_point_sample(pts, n, as_threads(num_threads))
    return _result(out, device, unbatched)


def ball_query(xyz, new_xyz, radius, nsample, *, num_threads: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``nsample`` neighbours of each query point within ``radius``.

    ``xyz``: (B, N, 3) points, ``new_xyz``: (B, M, 3) query centres (or both
    unbatched). A point is a neighbour iff its squared distance to the centre
    is strictly less than ``radius**2`` (double precision from the float32
    coordinates). Neighbours are taken in index order (the first ``nsample``,
    not the nearest) and a row with fewer is padded by repeating its first
    index, as PointNet++ does.

    Returns ``(idx, found)``: int64 (B, M, nsample) and bool (B, M). Rows of
    centres with no neighbour are all 0 and ``found`` is False there; mask
    them out rather than trusting index 0.
    """
    pts, device, unbatched = _as_cloud(xyz, "xyz")
    queries, _, q_unbatched = _as_cloud(new_xyz, "new_xyz")
    _same_batching(unbatched, q_unbatched, "xyz and new_xyz")
    if pts.shape[0] != queries.shape[0]:
        raise ValueError(f"xyz and new_xyz have different batch sizes ({pts.shape[0]} vs {queries.shape[0]})")
    r = as_radius(radius, "radius")
    k = _as_count(nsample, "nsample")
    idx, found = _core.ball_query(pts, queries, r, k, as_threads(num_threads))
    return _result(idx, device, unbatched), _result(found, device, unbatched)


def three_nn(unknown, known, *, num_threads: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The three nearest ``known`` points of every ``unknown`` point.

    ``unknown``: (B, n, 3), ``known``: (B, m, 3) (or both unbatched). Returns
    ``(dist, idx)``: float32 Euclidean distances and int64 indices, both
    (B, n, 3), nearest first, ties to the lower index. If m < 3 the last
    valid neighbour is repeated (m = 1: three copies of index 0; m = 2: the
    farther of the two twice), so :func:`three_interpolate_weights` still
    sums to 1.
    """
    u, device, unbatched = _as_cloud(unknown, "unknown")
    k, _, k_unbatched = _as_cloud(known, "known")
    _same_batching(unbatched, k_unbatched, "unknown and known")
    if u.shape[0] != k.shape[0]:
        raise ValueError(f"unknown and known have different batch sizes ({u.shape[0]} vs {k.shape[0]})")
    dist, idx = _core.three_nn(u, k, as_threads(num_threads))
    return _result(dist, device, unbatched), _result(idx, device, unbatched)


def three_interpolate_weights(dist: torch.Tensor) -> torch.Tensor:
    """Normalised inverse-distance weights of :func:`three_nn` distances.

    ``w = 1 / (dist + 1e-8)`` divided by its sum over the last dimension, so
    every row sums to 1. Plain torch operations on ``dist``'s device and dtype
    (differentiable, though the distances usually carry no gradient).
    ``dist`` must be a floating tensor of non-negative values.
    """
    if not isinstance(dist, torch.Tensor):
        raise ValueError(f"dist must be a torch tensor, got {type(dist).__name__}")
    if not dist.dtype.is_floating_point:
        raise ValueError(f"dist must be a floating tensor, got {dist.dtype}")
    if dist.dim() < 1 or dist.shape[-1] < 1:
        raise ValueError(f"dist must have a non-empty last dimension, got shape {tuple(dist.shape)}")
    if not bool((dist >= 0).all()):  # also rejects NaN
        raise ValueError("dist must hold non-negative distances (no NaN)")
    inv = 1.0 / (dist + 1e-8)
    return inv / inv.sum(dim=-1, keepdim=True)


def _as_seed(seed) -> int:
    if isinstance(seed, bool):
        raise ValueError(f"seed must be an integer or None, got {seed!r}")
    try:
        s = operator.index(seed)
    except TypeError:
        raise ValueError(f"seed must be an integer or None, got {seed!r}") from None
    if not 0 <= s < 2**64:
        raise ValueError(f"seed must be in [0, 2**64), got {s}")
    return s


def roi_pool_indices(
    points, boxes, num_sampled, *, enlarge: float = 1.0, seed: int | None = None, num_threads: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the points inside each (enlarged) box, sampled to a fixed count.

    ``points``: (N, 3) of one scan with ``boxes`` (K, 7), or batched (B, N, 3)
    with (B, K, 7). Boxes are LiDAR boxes ``(x, y, z, dx, dy, dz, heading)``,
    z the centre; each is enlarged by ``enlarge`` metres on every side
    (sizes + 2 * enlarge, OpenPCDet's RoIPointPool3d extra width) and tested
    with the point-in-box rule of :mod:`rote.geometry.boxes` (strict on the sides,
    inclusive on top and bottom).

    Sampling to ``num_sampled`` per box:

    * at least ``num_sampled`` points: the first ``num_sampled`` in index
      order; with an integer ``seed``, a uniformly random subset (kept in
      index order) that depends only on the seed, the batch item and the box
      index (not on the number of threads);
    * fewer: the points repeated cyclically (i0, i1, ..., i0, i1, ...);
    * none: all zeros, and ``empty`` is True.

    Returns ``(idx, empty)``: int64 (K, num_sampled) and bool (K,) (with a
    leading B for batched input) on the points' device.
    """
    pts, device, unbatched = _as_cloud(points, "points")
    b = _as_tensor(boxes, "boxes")
    if b.dtype not in _FLOAT_DTYPES:
        raise ValueError(f"boxes must be a float32 or float64 tensor, got {b.dtype}")
    want = (7,) if unbatched else (pts.shape[0], 7)
    if b.dim() != len(want) + 1 or b.shape[-1] != 7 or (not unbatched and b.shape[0] != pts.shape[0]):
        raise ValueError(
            "boxes must have shape (K, 7) for points (N, 3), or (B, K, 7) for points (B, N, 3) with the same B; "
            f"got boxes {tuple(b.shape)} with points {tuple(pts.shape[1:] if unbatched else pts.shape)}"
        )
    arr = b.detach().to(device="cpu", dtype=torch.float64).contiguous().numpy()
    arr = as_lidar_boxes(arr.reshape(-1, 7), "boxes").reshape(pts.shape[0], -1, 7)
    k = _as_count(num_sampled, "num_sampled")
    try:
        e = float(enlarge)
    except (TypeError, ValueError):
        raise ValueError(f"enlarge must be a number, got {enlarge!r}") from None
    if not np.isfinite(e) or e < 0:
        raise ValueError(f"enlarge must be finite and >= 0, got {enlarge!r}")
    random = seed is not None
    s = _as_seed(seed) if random else 0
    idx, empty = _core.roi_pool_indices(pts, arr, k, e, random, s, as_threads(num_threads))
    return _result(idx, device, unbatched), _result(empty, device, unbatched)


def nms(boxes, scores, iou_threshold, *, max_keep: int | None = None, num_threads: int | None = None) -> torch.Tensor:
    """Greedy bird's-eye-view rotated NMS of LiDAR boxes, :func:`rote.geometry.boxes.nms`
    with ``mode="bev"`` on tensors.

    ``boxes``: (K, 7), ``scores``: (K,). Boxes are visited by descending score
    (equal scores: lower index first) and a box is dropped if its BEV IoU
    with a kept box exceeds ``iou_threshold``. Returns the kept indices as an
    int64 tensor on the boxes' device, highest score first; at most
    ``max_keep`` of them when given.
    """
    b = _as_tensor(boxes, "boxes")
    s = _as_tensor(scores, "scores")
    if b.dtype not in _FLOAT_DTYPES or s.dtype not in _FLOAT_DTYPES:
        raise ValueError(f"boxes and scores must be float32 or float64 tensors, got {b.dtype} and {s.dtype}")
    device = b.device
    kept = _boxes_nms(
        b.detach().to(device="cpu", dtype=torch.float64).numpy(),
        s.detach().to(device="cpu", dtype=torch.float64).numpy(),
        iou_threshold,
        mode="bev",
        max_keep=max_keep,
        num_threads=num_threads,
    )
    return _result(np.ascontiguousarray(kept, dtype=np.int64), device, False)
