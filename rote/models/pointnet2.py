"""PointNet++ building blocks (Qi et al., NeurIPS 2017) on rote's index ops.

The ops of :mod:`rote.geometry.ops` (furthest point sampling, ball query, three
nearest neighbours) return indices; gathering, the shared MLPs and pooling
are torch, so everything here is differentiable and runs on any device (the
index ops run on the CPU; their inputs and outputs are moved as needed).
"""

from __future__ import annotations

import torch
from torch import nn


def core_ops():
    try:
        from rote.geometry import ops
    except ImportError as exc:  # pragma: no cover - depends on the build
        raise ImportError(f"rote.models needs rote.geometry.ops (the compiled index ops): {exc}") from exc
    return ops


def _on_cpu(*tensors):
    return [t.detach().to("cpu", torch.float32).contiguous() for t in tensors]


def furthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """(B, npoint) int64 indices of furthest point sampling, on xyz's device."""
    (x,) = _on_cpu(xyz)
    return core_ops().furthest_point_sample(x, int(npoint)).to(xyz.device)


def ball_query(xyz, new_xyz, radius: float, nsample: int):
    x, q = _on_cpu(xyz, new_xyz)
    idx, found = core_ops().ball_query(x, q, float(radius), int(nsample))
    return idx.to(xyz.device), found.to(xyz.device)


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), idx (B, ...) -> (B, ..., C): out[b, ...] = values[b, idx[b, ...]]."""
    b, n, c = values.shape
    if c < 4:  # few channels: torch.gather is as fast
        flat = idx.reshape(b, -1)
        out = torch.gather(values, 1, flat[..., None].expand(-1, -1, c))
        return out.reshape(*idx.shape, c)
    # Rows of the flattened (B * N, C) values: 3-5x faster than torch.gather
    # over an expanded index on a CPU once C is in the tens.
    offsets = torch.arange(b, device=idx.device)[:, None] * n
    rows = (idx.reshape(b, -1) + offsets).reshape(-1)
    return values.reshape(b * n, c).index_select(0, rows).reshape(*idx.shape, c)


class MLP(nn.Module):
    """A shared MLP over the last dimension: (Linear [+ BatchNorm] + ReLU) per
    layer, channels[0] -> ... -> channels[-1]. Channel-last linear layers are
    much faster on CPUs than the equivalent 1x1 convolutions."""

    def __init__(self, channels, *, bn: bool = True, last_relu: bool = True):
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(i, o, bias=not bn) for i, o in zip(channels[:-1], channels[1:]))
        self.norms = nn.ModuleList(nn.BatchNorm1d(o) for o in channels[1:]) if bn else None
        self.last_relu = last_relu
        self.out_channels = channels[-1]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.after_first_linear(self.linears[0](x))

    def after_first_linear(self, x: torch.Tensor) -> torch.Tensor:
        """The rest of the MLP on the output of its first linear layer."""
        shape = x.shape[:-1]
        x = x.reshape(-1, x.shape[-1])
        for i, lin in enumerate(self.linears):
            if i:
                x = lin(x)
            if self.norms is not None:
                x = self.norms[i](x)
            if self.last_relu or i + 1 < len(self.linears):
                x = torch.relu(x)
        return x.reshape(*shape, x.shape[-1])


def shared_mlp(channels, *, bn: bool = True) -> MLP:
    return MLP(channels, bn=bn)


class SetAbstraction(nn.Module):
    """Multi-scale-grouping set abstraction: sample ``npoint`` centres by
    furthest point sampling, group the neighbours within each radius (ball
    query), run a shared MLP on (relative xyz, features) and max-pool.
    ``npoint=None`` groups all points around the origin (global pooling)."""

    def __init__(self, npoint, radii, nsamples, in_channels: int, mlps, *, bn: bool = True):
        super().__init__()
        if npoint is not None and npoint < 1:
            raise ValueError(f"npoint must be positive or None, got {npoint}")
        if len(radii) != len(nsamples) or len(radii) != len(mlps):
            raise ValueError("radii, nsamples and mlps must have one entry per scale")
        self.npoint, self.radii, self.nsamples = npoint, list(radii), list(nsamples)
        self.mlps = nn.ModuleList(shared_mlp([in_channels + 3, *mlp], bn=bn) for mlp in mlps)
        self.out_channels = sum(mlp[-1] for mlp in mlps)

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None):
        """xyz (B, N, 3), features (B, N, C) or None -> new_xyz (B, M, 3),
        new_features (B, M, C'), centre indices (B, M) (None when global)."""
        if self.npoint is None:
            grouped = xyz if features is None else torch.cat([xyz, features], dim=2)  # (B, N, 3 + C)
            out = [mlp(grouped).amax(dim=1, keepdim=True) for mlp in self.mlps]
            return xyz.new_zeros(xyz.shape[0], 1, 3), torch.cat(out, dim=2), None
        centre_idx = furthest_point_sample(xyz, min(self.npoint, xyz.shape[1]))
        new_xyz = gather_points(xyz, centre_idx)
        outs = []
        for radius, nsample, mlp in zip(self.radii, self.nsamples, self.mlps):
            idx, found = ball_query(xyz, new_xyz, radius, nsample)
            pooled = mlp.after_first_linear(grouped_first_linear(mlp.linears[0], xyz, features, new_xyz, idx))
            pooled = pooled.amax(dim=2)  # (B, M, C')
            outs.append(pooled * found[..., None].to(pooled.dtype))  # empty balls give zeros
        return new_xyz, torch.cat(outs, dim=2), centre_idx


def grouped_first_linear(linear: nn.Linear, xyz, features, new_xyz, idx):
    """``linear`` on the grouped (xyz - centre, features) of each centre's
    neighbours idx (B, M, k), without building them: being linear, it is the
    per-point ``W_xyz xyz + W_f f`` gathered, minus ``W_xyz centre``. The same
    numbers up to rounding at a quarter of the work (k neighbours per centre
    outnumber the points) -> (B, M, k, C')."""
    w_xyz = linear.weight[:, :3]
    per_point = xyz @ w_xyz.T
    if features is not None:
        per_point = per_point + features @ linear.weight[:, 3:].T
    out = gather_points(per_point, idx) - (new_xyz @ w_xyz.T)[:, :, None, :]
    return out if linear.bias is None else out + linear.bias


class FeaturePropagation(nn.Module):
    """Interpolate coarse features to finer points (inverse-distance weights
    of the three nearest neighbours), concatenate the skip features, shared
    MLP."""

    def __init__(self, channels, *, bn: bool = True):
        super().__init__()
        self.mlp = shared_mlp(channels, bn=bn)
        self.out_channels = channels[-1]

    def forward(self, fine_xyz, coarse_xyz, fine_features, coarse_features):
        u, k = _on_cpu(fine_xyz, coarse_xyz)
        ops = core_ops()
        dist, idx = ops.three_nn(u, k)
        weights = ops.three_interpolate_weights(dist).to(coarse_features.device, coarse_features.dtype)
        idx = idx.to(coarse_features.device)
        interpolated = (gather_points(coarse_features, idx) * weights[..., None]).sum(dim=2)  # (B, n, C)
        if fine_features is not None:
            interpolated = torch.cat([interpolated, fine_features], dim=2)
        return self.mlp(interpolated)


class PointNet2MSG(nn.Module):
    """The PointRCNN backbone: set abstraction levels down, feature
    propagation back up to every input point."""

    def __init__(self, in_channels: int, sa_levels, fp_mlps):
        super().__init__()
        if len(fp_mlps) != len(sa_levels):
            raise ValueError(
                f"backbone: {len(sa_levels)} set abstraction levels need as many fp_mlps, got {len(fp_mlps)}"
            )
        self.sa = nn.ModuleList()
        channels = [in_channels]
        c = in_channels
        for level in sa_levels:
            sa = SetAbstraction(level["npoint"], level["radii"], level["nsamples"], c, level["mlps"])
            self.sa.append(sa)
            c = sa.out_channels
            channels.append(c)
        self.fp = nn.ModuleList()
        for i in reversed(range(len(fp_mlps))):
            coarse = fp_mlps[i + 1][-1] if i + 1 < len(fp_mlps) else channels[-1]
            self.fp.insert(0, FeaturePropagation([coarse + channels[i], *fp_mlps[i]]))
        self.out_channels = fp_mlps[0][-1]

    def forward(self, xyz: torch.Tensor, features: torch.Tensor | None):
        """xyz (B, N, 3), features (B, N, C) or None -> per-point features (B, N, C')."""
        xyzs, feats = [xyz], [features]
        for sa in self.sa:
            new_xyz, new_feat, _ = sa(xyzs[-1], feats[-1])
            xyzs.append(new_xyz)
            feats.append(new_feat)
        f = feats[-1]
        for i in reversed(range(len(self.fp))):
            f = self.fp[i](xyzs[i], xyzs[i + 1], feats[i], f)
        return f
