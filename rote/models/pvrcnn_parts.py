"""PV-RCNN's feature stages: the 3D sparse backbone (OpenPCDet's
VoxelBackBone8x), height compression and the 2D BEV backbone, the voxel set
abstraction of keypoints, the keypoint segmentation head and RoI-grid
pooling with the refinement head."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rote.geometry.boxes import points_in_boxes
from rote.geometry.sparse import SparseConv3d, SparseTensor, SubMConv3d
from rote.models.box_coding import RoIResidualCoder, rotate_z
from rote.models.point_head import fc_layers
from rote.models.pointnet2 import MLP, ball_query, gather_points, shared_mlp
from rote.models.roi_head import RoIHead


def _conv_out(n: int, k: int, s: int, p: int) -> int:
    return (n + 2 * p - k) // s + 1


class SparseBlock(nn.Module):
    """A sparse conv (submanifold or strided) + BatchNorm + ReLU."""

    def __init__(self, conv):
        super().__init__()
        self.conv = conv
        self.norm = nn.BatchNorm1d(conv.out_channels, eps=1e-3, momentum=0.01)

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.conv(x)
        return x.replace_feature(torch.relu(self.norm(x.features)))


class Backbone3D(nn.Module):
    """conv_input (SubM) and stage 1 at full resolution, stages 2-4 each a
    stride-2 SparseConv3d and two SubM convs, then the output conv along z
    (kernel (3, 1, 1), stride (2, 1, 1)). ``channels`` = (input, stage 1..4)."""

    STAGE_PADDING = (None, 1, 1, (0, 1, 1))

    def __init__(self, in_channels: int, channels, out_channels: int):
        super().__init__()
        c0, c1, c2, c3, c4 = channels
        self.conv_input = SparseBlock(SubMConv3d(in_channels, c0, 3, bias=False, indice_key="subm1"))
        self.conv1 = SparseBlock(SubMConv3d(c0, c1, 3, bias=False, indice_key="subm1"))
        stages = []
        for i, (cin, cout) in enumerate(((c1, c2), (c2, c3), (c3, c4)), start=2):
            stages.append(
                nn.Sequential(
                    SparseBlock(
                        SparseConv3d(cin, cout, 3, 2, self.STAGE_PADDING[i - 1], bias=False, indice_key=f"spconv{i}")
                    ),
                    SparseBlock(SubMConv3d(cout, cout, 3, bias=False, indice_key=f"subm{i}")),
                    SparseBlock(SubMConv3d(cout, cout, 3, bias=False, indice_key=f"subm{i}")),
                )
            )
        self.conv2, self.conv3, self.conv4 = stages
        self.conv_out = SparseBlock(
            SparseConv3d(c4, out_channels, (3, 1, 1), (2, 1, 1), 0, bias=False, indice_key="spconv_down2")
        )
        self.stage_channels = (c1, c2, c3, c4)
        self.out_channels = out_channels

    @classmethod
    def out_shape(cls, shape) -> tuple[int, int, int]:
        """(z, y, x) grid of the output conv for an input grid ``shape``."""
        z, y, x = shape
        for p in cls.STAGE_PADDING[1:]:
            pz, py, px = p if isinstance(p, tuple) else (p, p, p)
            z, y, x = _conv_out(z, 3, 2, pz), _conv_out(y, 3, 2, py), _conv_out(x, 3, 2, px)
        return _conv_out(z, 3, 2, 0), y, x

    def forward(self, x: SparseTensor):
        """-> the stage outputs (x_conv1..4) and the output conv's SparseTensor."""
        x1 = self.conv1(self.conv_input(x))
        x2 = self.conv2(x1)
        x3 = self.conv3(x2)
        x4 = self.conv4(x3)
        return [x1, x2, x3, x4], self.conv_out(x4)


def height_compression(x: SparseTensor) -> torch.Tensor:
    """Dense (B, C * D, H, W) bird's-eye-view map of a sparse tensor (C, D stacked)."""
    dense = x.to_dense()  # (B, C, D, H, W)
    b, c, d, h, w = dense.shape
    return dense.reshape(b, c * d, h, w)


def _conv_bn(cin, cout, stride=1, padding=1):
    return [
        nn.Conv2d(cin, cout, 3, stride=stride, padding=padding, bias=False),
        nn.BatchNorm2d(cout, eps=1e-3, momentum=0.01),
        nn.ReLU(),
    ]


class BEVBackbone(nn.Module):
    """OpenPCDet's BaseBEVBackbone: per block a (zero-padded) strided 3x3
    conv and ``layer_nums`` 3x3 convs; each block's output is upsampled by a
    transposed conv to a common stride and all are concatenated."""

    def __init__(self, in_channels: int, cfg: dict):
        super().__init__()
        self.blocks, self.deblocks = nn.ModuleList(), nn.ModuleList()
        c = in_channels
        for n, stride, filters, up, up_filters in zip(
            cfg["layer_nums"],
            cfg["layer_strides"],
            cfg["num_filters"],
            cfg["upsample_strides"],
            cfg["num_upsample_filters"],
        ):
            layers = [nn.ZeroPad2d(1), *_conv_bn(c, filters, stride, 0)]
            for _ in range(n):
                layers += _conv_bn(filters, filters)
            self.blocks.append(nn.Sequential(*layers))
            self.deblocks.append(
                nn.Sequential(
                    nn.ConvTranspose2d(filters, up_filters, up, stride=up, bias=False),
                    nn.BatchNorm2d(up_filters, eps=1e-3, momentum=0.01),
                    nn.ReLU(),
                )
            )
            c = filters
        self.out_channels = sum(cfg["num_upsample_filters"])

    @staticmethod
    def out_shape(cfg: dict, shape) -> tuple[int, int]:
        """(H, W) of the output for an input map (H, W); ValueError when the upsampled blocks disagree."""
        h, w = shape
        sizes = []
        for stride, up in zip(cfg["layer_strides"], cfg["upsample_strides"]):
            h, w = _conv_out(h + 2, 3, stride, 0), _conv_out(w + 2, 3, stride, 0)
            sizes.append((h * up, w * up))
        if len(set(sizes)) != 1:
            raise ValueError(
                f"config: the BEV blocks upsample to different sizes {sizes} for a {shape} BEV map; "
                "choose point_range / voxel size so that the map divides by the layer strides"
            )
        return sizes[0]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ups = []
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            ups.append(deblock(x))
        return torch.cat(ups, dim=1)


# ---------------------------------------------------------------- keypoints


class GroupPool(nn.Module):
    """Multi-scale grouping around given centres (PointNet++ set abstraction
    without the sampling): per radius, ball-query the source points, run a
    shared MLP on (relative xyz, features) and max-pool; empty balls give zeros."""

    def __init__(self, in_channels: int, radii, nsamples, mlps):
        super().__init__()
        if not (len(radii) == len(nsamples) == len(mlps)) or not radii:
            raise ValueError("config: a grouping needs as many radii, nsamples and mlps (>= 1)")
        self.radii, self.nsamples = list(radii), list(nsamples)
        self.mlps = nn.ModuleList(shared_mlp([in_channels + 3, *m]) for m in mlps)
        self.out_channels = sum(m[-1] for m in mlps)

    def forward(self, xyz, features, centres):
        """xyz (N, 3), features (N, C), centres (M, 3) -> (M, C'); zeros when there are no source points."""
        if not len(xyz):
            return features.new_zeros(len(centres), self.out_channels)
        outs = []
        for radius, nsample, mlp in zip(self.radii, self.nsamples, self.mlps):
            idx, found = ball_query(xyz[None], centres[None], radius, nsample)
            rel = gather_points(xyz[None], idx)[0] - centres[:, None, :]
            grouped = torch.cat([rel, gather_points(features[None], idx)[0]], dim=2)
            outs.append(mlp(grouped).amax(dim=1) * found[0, :, None].to(rel.dtype))
        return torch.cat(outs, dim=1)


def voxel_centres(indices: torch.Tensor, stride: int, voxel_size, point_range) -> torch.Tensor:
    """LiDAR-frame centres (M, 3) of the sites (batch, z, y, x) of a stage with ``stride``."""
    size = torch.as_tensor(voxel_size, dtype=torch.float32, device=indices.device) * stride
    lo = torch.as_tensor(point_range[:3], dtype=torch.float32, device=indices.device)
    return (indices[:, [3, 2, 1]].float() + 0.5) * size + lo


def bev_interpolate(bev: torch.Tensor, xy: torch.Tensor, stride: int, voxel_size, point_range) -> torch.Tensor:
    """Bilinear BEV features (M, C) at LiDAR points xy (M, 2) of one scan's map bev (C, H, W)."""
    _, h, w = bev.shape
    u = (xy[:, 0] - point_range[0]) / (voxel_size[0] * stride) - 0.5  # pixel centres at integers
    v = (xy[:, 1] - point_range[1]) / (voxel_size[1] * stride) - 0.5
    grid = torch.stack([2 * u / max(w - 1, 1) - 1, 2 * v / max(h - 1, 1) - 1], dim=1).to(bev.dtype)
    out = F.grid_sample(bev[None], grid[None, None], mode="bilinear", padding_mode="border", align_corners=True)
    return out[0, :, 0].t()


class VoxelSetAbstraction(nn.Module):
    """Keypoint features: raw points, the four backbone stages (ball query on
    voxel centres) and the BEV map (bilinear), concatenated and fused by a
    Linear + BatchNorm + ReLU."""

    STAGES = ("x_conv1", "x_conv2", "x_conv3", "x_conv4")
    STRIDES = (1, 2, 4, 8)

    def __init__(self, cfg: dict, raw_channels: int, stage_channels, bev_channels: int, voxel_size, point_range):
        super().__init__()
        self.cfg = cfg
        self.voxel_size, self.point_range = list(voxel_size), list(point_range)
        layers = cfg["layers"]
        self.raw = GroupPool(raw_channels, **layers["raw_points"])
        self.stages = nn.ModuleList(GroupPool(c, **layers[name]) for name, c in zip(self.STAGES, stage_channels))
        self.in_channels = self.raw.out_channels + sum(s.out_channels for s in self.stages) + bev_channels
        self.fusion = MLP([self.in_channels, cfg["out_channels"]])
        self.out_channels = cfg["out_channels"]

    def forward(self, keypoints, raw_xyz, raw_feats, stages, bev, bev_stride: int, batch_index_of_raw):
        """keypoints (B, K, 3); raw points (N, 3) / (N, F) with their batch
        index; stage SparseTensors; BEV map (B, C, H, W). Returns fused
        (B, K, C) and pre-fusion (B, K, C_in) features."""
        per_scan = []
        for b in range(keypoints.shape[0]):
            kp = keypoints[b]
            sel = batch_index_of_raw == b
            parts = [self.raw(raw_xyz[sel], raw_feats[sel], kp)]
            for pool, stride, x in zip(self.stages, self.STRIDES, stages):
                rows = x.indices[:, 0] == b
                centres = voxel_centres(x.indices[rows], stride, self.voxel_size, self.point_range)
                parts.append(pool(centres, x.features[rows], kp))
            parts.append(bev_interpolate(bev[b], kp[:, :2], bev_stride, self.voxel_size, self.point_range))
            per_scan.append(torch.cat(parts, dim=1))
        before = torch.stack(per_scan)
        return self.fusion(before), before


def keypoint_labels(keypoints: torch.Tensor, gt_boxes: torch.Tensor, extra_width) -> torch.Tensor:
    """(B, K) int64 foreground labels of keypoints: 1 inside a ground-truth
    box, -1 (ignored) in the box enlarged by ``extra_width`` but outside it or
    inside an ignored box (negative class), else 0."""
    kp = keypoints.detach().cpu().numpy()
    gt_all = gt_boxes.detach().cpu().double().numpy()
    extra = np.asarray(extra_width, dtype=np.float64)
    out = np.zeros(kp.shape[:2], dtype=np.int64)
    for b in range(len(kp)):
        gt = gt_all[b][gt_all[b][:, 7] > 0, :7]
        ignored = gt_all[b][gt_all[b][:, 7] < 0, :7]
        lab = out[b]
        if len(ignored):
            lab[points_in_boxes(kp[b], ignored) >= 0] = -1
        if len(gt):
            big = gt.copy()
            big[:, 3:6] += extra
            near = points_in_boxes(kp[b], big) >= 0
            inside = points_in_boxes(kp[b], gt) >= 0
            lab[near & ~inside] = -1
            lab[inside] = 1
    return torch.from_numpy(out).to(keypoints.device)


# ---------------------------------------------------------------- RoI grid


def roi_grid_points(rois: torch.Tensor, grid_size: int) -> torch.Tensor:
    """(R, G^3, 3) LiDAR-frame centres of the G x G x G cells of each RoI (R, 7)."""
    steps = (torch.arange(grid_size, dtype=rois.dtype, device=rois.device) + 0.5) / grid_size - 0.5
    gx, gy, gz = torch.meshgrid(steps, steps, steps, indexing="ij")
    unit = torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)  # (G^3, 3) in [-0.5, 0.5]
    local = unit[None] * rois[:, None, 3:6]
    return rotate_z(local, rois[:, 6]) + rois[:, None, 0:3]


class RoIGridHead(nn.Module):
    """RoI-grid pooling of (segmentation-weighted) keypoint features and the
    refinement head: an IoU-guided confidence and box residuals (the
    PointRCNN RoI coder). Sampling and box/corner losses are PointRCNN's
    (:class:`rote.models.roi_head.RoIHead`); the confidence target is the
    IoU scaled between ``cls_bg_thresh`` and ``cls_fg_thresh`` (OpenPCDet's
    ``roi_iou`` score type)."""

    sample = RoIHead.sample
    _with_jittered_gt = RoIHead._with_jittered_gt
    _box_losses = RoIHead.loss

    def __init__(self, keypoint_channels: int, cfg: dict):
        super().__init__()
        self.cfg = cfg
        self.grid_size = int(cfg["grid_size"])
        self.pool = GroupPool(keypoint_channels, cfg["radii"], cfg["nsamples"], cfg["mlps"])
        self.shared = MLP([self.pool.out_channels * self.grid_size**3, *cfg["shared_fc"]])
        self.dropout = nn.Dropout(cfg["dropout"]) if cfg["dropout"] > 0 else nn.Identity()
        c = cfg["shared_fc"][-1]
        self.cls_layers = fc_layers(c, cfg["cls_fc"], 1)
        self.reg_layers = fc_layers(c, cfg["reg_fc"], RoIResidualCoder.code_size)
        nn.init.normal_(self.reg_layers.out.weight, std=0.001)
        nn.init.zeros_(self.reg_layers.out.bias)

    def forward(self, keypoints, keypoint_features, rois, batch_index):
        """keypoints (B, K, 3), features (B, K, C), rois (R, 7) with batch
        index (R,) -> confidence logits (R,), box codes (R, 7)."""
        g3 = self.grid_size**3
        pooled = keypoint_features.new_zeros(len(rois), g3, self.pool.out_channels)
        for b in range(keypoints.shape[0]):
            sel = torch.nonzero(batch_index == b).flatten()
            if not len(sel):
                continue
            grid = roi_grid_points(rois[sel].detach(), self.grid_size).reshape(-1, 3)
            pooled[sel] = self.pool(keypoints[b], keypoint_features[b], grid).reshape(len(sel), g3, -1)
        f = self.dropout(self.shared(pooled.reshape(len(rois), -1)))
        return self.cls_layers(f).reshape(-1), self.reg_layers(f).reshape(-1, RoIResidualCoder.code_size)

    def loss(self, cls_logits, codes, rois, matched, iou) -> dict:
        out = self._box_losses(cls_logits, codes, rois, matched, iou)
        s = self.cfg["sampler"]
        lo, hi = s["cls_bg_thresh"], s["cls_fg_thresh"]
        target = ((iou - lo) / (hi - lo)).clamp(0.0, 1.0)
        out["rcnn_cls"] = F.binary_cross_entropy_with_logits(cls_logits, target) * self.cfg["cls_weight"]
        return out

    @staticmethod
    def decode(codes, rois):
        return RoIResidualCoder.decode(codes, rois)
