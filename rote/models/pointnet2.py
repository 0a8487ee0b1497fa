"""PointNet++ building blocks (Qi et al., NeurIPS 2017) on rote's index ops.

The ops of :mod:`rote.ops` (furthest point sampling, ball query, three
nearest neighbours) return indices; gathering, the shared MLPs and pooling
are torch, so everything here is differentiable and runs on any device (the
index ops run on the CPU; their inputs and outputs are moved as needed).
"""

from __future__ import annotations

import torch
from torch import nn


def _ops():
    try:
        from .. import ops
    except ImportError as exc:  # pragma: no cover - depends on the build
        raise ImportError(f"rote.models needs rote.ops (the compiled index ops): {exc}") from exc
    return ops


def _on_cpu(*tensors):
    return [t.detach().to("cpu", torch.float32).contiguous() for t in tensors]


def furthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """(B, npoint) int64 indices of furthest point sampling, on xyz's device."""
    (x,) = _on_cpu(xyz)
    return _ops().furthest_point_sample(x, int(npoint)).to(xyz.device)


def ball_query(xyz, new_xyz, radius: float, nsample: int):
    x, q = _on_cpu(xyz, new_xyz)
    idx, found = _ops().ball_query(x, q, float(radius), int(nsample))
    return idx.to(xyz.device), found.to(xyz.device)


def gather_points(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), idx (B, ...) -> (B, ..., C)."""
    b = values.shape[0]
    flat = idx.reshape(b, -1)
    out = torch.gather(values, 1, flat[..., None].expand(-1, -1, values.shape[-1]))
    return out.reshape(*idx.shape, values.shape[-1])


def gather_features(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """features (B, C, N), idx (B, ...) -> (B, C, ...)."""
    b, c, _ = features.shape
    flat = idx.reshape(b, 1, -1).expand(-1, c, -1)
    return torch.gather(features, 2, flat).reshape(b, c, *idx.shape[1:])


def shared_mlp(channels, *, dim: int = 2, bn: bool = True) -> nn.Sequential:
    """1x1 convolutions (+ batch norm) + ReLU over channels[0] -> ... -> channels[-1]."""
    conv = nn.Conv2d if dim == 2 else nn.Conv1d
    norm = nn.BatchNorm2d if dim == 2 else nn.BatchNorm1d
    layers = []
    for cin, cout in zip(channels[:-1], channels[1:]):
        layers.append(conv(cin, cout, kernel_size=1, bias=not bn))
        if bn:
            layers.append(norm(cout))
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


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
        """xyz (B, N, 3), features (B, C, N) or None -> new_xyz (B, M, 3),
        new_features (B, C', M), centre indices (B, M) (None when global)."""
        if self.npoint is None:
            grouped = xyz.transpose(1, 2)[:, :, None, :]  # (B, 3, 1, N)
            if features is not None:
                grouped = torch.cat([grouped, features[:, :, None, :]], dim=1)
            out = [mlp(grouped).amax(dim=3) for mlp in self.mlps]
            return xyz.new_zeros(xyz.shape[0], 1, 3), torch.cat(out, dim=1), None
        centre_idx = furthest_point_sample(xyz, min(self.npoint, xyz.shape[1]))
        new_xyz = gather_points(xyz, centre_idx)
        outs = []
        for radius, nsample, mlp in zip(self.radii, self.nsamples, self.mlps):
            idx, found = ball_query(xyz, new_xyz, radius, nsample)
            rel = (gather_points(xyz, idx) - new_xyz[:, :, None, :]).permute(0, 3, 1, 2)  # (B, 3, M, k)
            grouped = rel if features is None else torch.cat([rel, gather_features(features, idx)], dim=1)
            grouped = grouped * found[:, None, :, None].to(grouped.dtype)  # empty balls give zeros
            outs.append(mlp(grouped).amax(dim=3))
        return new_xyz, torch.cat(outs, dim=1), centre_idx


class FeaturePropagation(nn.Module):
    """Interpolate coarse features to finer points (inverse-distance weights
    of the three nearest neighbours), concatenate the skip features, shared
    MLP."""

    def __init__(self, channels, *, bn: bool = True):
        super().__init__()
        self.mlp = shared_mlp(channels, dim=1, bn=bn)
        self.out_channels = channels[-1]

    def forward(self, fine_xyz, coarse_xyz, fine_features, coarse_features):
        u, k = _on_cpu(fine_xyz, coarse_xyz)
        ops = _ops()
        dist, idx = ops.three_nn(u, k)
        weights = ops.three_interpolate_weights(dist).to(coarse_features.device, coarse_features.dtype)
        idx = idx.to(coarse_features.device)
        interpolated = (gather_features(coarse_features, idx) * weights[:, None]).sum(dim=3)  # (B, C, n)
        if fine_features is not None:
            interpolated = torch.cat([interpolated, fine_features], dim=1)
        return self.mlp(interpolated)


class PointNet2MSG(nn.Module):
    """The PointRCNN backbone: set abstraction levels down, feature
    propagation back up to every input point."""

    def __init__(self, in_channels: int, sa_levels, fp_mlps):
        super().__init__()
        if len(fp_mlps) != len(sa_levels):
            raise ValueError(f"backbone: {len(sa_levels)} set abstraction levels need as many fp_mlps, "
                             f"got {len(fp_mlps)}")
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
        """xyz (B, N, 3), features (B, C, N) or None -> per-point features (B, C', N)."""
        xyzs, feats = [xyz], [features]
        for sa in self.sa:
            new_xyz, new_feat, _ = sa(xyzs[-1], feats[-1])
            xyzs.append(new_xyz)
            feats.append(new_feat)
        f = feats[-1]
        for i in reversed(range(len(self.fp))):
            f = self.fp[i](xyzs[i], xyzs[i + 1], feats[i], f)
        return f
