"""PV-RCNN (Shi et al., CVPR 2020) on rote's core.

Voxels (mean VFE) go through a 3D sparse backbone (four stages, 8x
downsampling) whose output is compressed along z into a bird's-eye-view map;
a 2D backbone and an anchor head turn it into proposals (rotated NMS). The
voxel set abstraction encodes keypoints (furthest point sampling of the raw
points) from the raw points, the four backbone stages and the BEV map; a
keypoint segmentation head weights them, and RoI-grid pooling (G x G x G grid
points per proposal) feeds the refinement head (IoU-guided confidence and
box residuals).

``model(batch)`` takes a collated batch as :class:`rote.models.PointRCNN`
does: ``points`` (B, N, 3 + F) (F = 1 with ``data.use_intensity``; points
outside ``data.point_range`` are ignored) and, in training, ``gt_boxes``
(B, K, 8) with 1-based classes (0 padding, negative = ignored). Training
mode returns a dict of losses, ``loss`` their sum (keys in
:data:`LOSS_KEYS`, plus the counts ``rpn_fg``, ``point_fg``, ``roi_fg``);
eval mode one dict per scan: ``boxes`` (D, 7), ``scores`` (D,), ``labels``
(D,) 1-based. :meth:`PVRCNN.results` turns those into the prediction layout
(``name``, ``score``, ``boxes_lidar``).

Configs: ``load_pvrcnn_config("paper")`` (OpenPCDet's KITTI sizes) or
``"small"`` (a 2-core CPU network), or a YAML path (a file that names a base
sets only what it changes: :mod:`rote.models.config`) / dict with exactly the
keys of ``rote/configs/pvrcnn_paper.yaml``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from rote.geometry.sparse import SparseTensor, mean_voxel_features, voxel_grid_shape, voxelize
from rote.models.config import ConfigSchema
from rote.models.point_head import fc_layers
from rote.models.pointnet2 import core_ops
from rote.models.pointrcnn import Checkpointed, PointRCNN, nms_proposals, sample_training_rois
from rote.models.pvrcnn_anchor import AnchorHead
from rote.models.pvrcnn_parts import (
    Backbone3D,
    BEVBackbone,
    RoIGridHead,
    VoxelSetAbstraction,
    height_compression,
    keypoint_labels,
)

PVRCNN_BUILTIN = {"paper": "pvrcnn_paper.yaml", "small": "pvrcnn_small.yaml"}
FORMAT = "rote.PVRCNN/1"
LOSS_KEYS = ("rpn_cls", "rpn_box", "rpn_dir", "point_cls", "rcnn_cls", "rcnn_box", "rcnn_corner", "loss")


# ---------------------------------------------------------------- config


def _check_pvrcnn_values(cfg: dict) -> None:
    m, d = cfg["model"], cfg["data"]
    if not m["classes"]:
        raise ValueError("config: model.classes is empty")
    if len(d["point_range"]) != 6 or len(m["voxel"]["size"]) != 3:
        raise ValueError(
            "config: data.point_range is [xmin, ymin, zmin, xmax, ymax, zmax] and model.voxel.size [vx, vy, vz]"
        )
    if len(m["backbone_3d"]["channels"]) != 5:
        raise ValueError("config: model.backbone_3d.channels is [conv_input, stage1, stage2, stage3, stage4]")
    b2 = m["backbone_2d"]
    if len({len(b2[k]) for k in b2}) != 1 or not b2["layer_nums"]:
        raise ValueError("config: model.backbone_2d lists need one entry per block (>= 1)")
    a = m["anchor_head"]
    if not a["rotations"] or a["num_dir_bins"] < 1:
        raise ValueError("config: model.anchor_head needs rotations and num_dir_bins >= 1")
    for i, anc in enumerate(a["anchors"]):
        if len(anc["size"]) != 3 or min(anc["size"]) <= 0 or not anc["unmatched"] <= anc["matched"]:
            raise ValueError(
                f"config: model.anchor_head.anchors[{i}] needs a positive size [dx, dy, dz] and unmatched <= matched"
            )
    r = m["roi_head"]
    if r["grid_size"] < 1 or m["vsa"]["num_keypoints"] < 1:
        raise ValueError("config: model.roi_head.grid_size and model.vsa.num_keypoints must be positive")
    s = r["sampler"]
    if not s["cls_bg_thresh"] < s["cls_fg_thresh"]:
        raise ValueError("config: model.roi_head.sampler.cls_bg_thresh must be below cls_fg_thresh")


PVRCNN_SCHEMA = ConfigSchema(PVRCNN_BUILTIN, _check_pvrcnn_values)


def load_pvrcnn_config(spec="small") -> dict:
    """A validated PV-RCNN config dict from ``paper``, ``small``, a YAML path or a dict."""
    return PVRCNN_SCHEMA.load(spec)


# ---------------------------------------------------------------- model


class PVRCNN(Checkpointed, nn.Module):
    checkpoint_format = FORMAT

    def __init__(self, config="small"):
        super().__init__()
        self.config = load_pvrcnn_config(config)
        m, d = self.config["model"], self.config["data"]
        self.classes = list(m["classes"])
        self.num_point_features = 1 if d["use_intensity"] else 0
        self.point_range = [float(v) for v in d["point_range"]]
        self.voxel_size = [float(v) for v in m["voxel"]["size"]]
        nz, ny, nx = voxel_grid_shape(self.voxel_size, self.point_range)
        self.grid_shape = (nz + 1, ny, nx)  # one extra z layer, as OpenPCDet's sparse_shape
        out_z, out_y, out_x = Backbone3D.out_shape(self.grid_shape)
        if min(out_z, out_y, out_x) < 1:
            raise ValueError(
                f"config: the voxel grid {self.grid_shape} (z, y, x) is too small for 8x "
                "downsampling and the output conv along z; use smaller voxels or a larger range"
            )
        b3 = m["backbone_3d"]
        self.backbone_3d = Backbone3D(3 + self.num_point_features, b3["channels"], b3["out_channels"])
        self.bev_stride = self.grid_shape[1] // out_y if out_y else 8
        bev_channels = b3["out_channels"] * out_z
        self.backbone_2d = BEVBackbone(bev_channels, m["backbone_2d"])
        head_shape = BEVBackbone.out_shape(m["backbone_2d"], (out_y, out_x))
        self.anchor_head = AnchorHead(
            self.backbone_2d.out_channels, self.classes, m["anchor_head"], self.point_range, head_shape
        )
        self.vsa = VoxelSetAbstraction(
            m["vsa"],
            self.num_point_features,
            self.backbone_3d.stage_channels,
            bev_channels,
            self.voxel_size,
            self.point_range,
        )
        ph = m["point_head"]
        self.point_head = fc_layers(self.vsa.in_channels, ph["cls_fc"], 1)
        nn.init.constant_(self.point_head.out.bias, -float(np.log((1 - 0.01) / 0.01)))
        self.roi_head = RoIGridHead(self.vsa.out_channels, m["roi_head"])

    # ---------------------------------------------------------------- stages
    def _voxels(self, points: torch.Tensor) -> SparseTensor:
        vcfg = self.config["model"]["voxel"]
        max_voxels = vcfg["max_voxels"]["train" if self.training else "test"]
        feats, coords = [], []
        for b in range(points.shape[0]):
            v = voxelize(
                points[b],
                self.voxel_size,
                self.point_range,
                max_points_per_voxel=vcfg["max_points_per_voxel"],
                max_voxels=max_voxels,
            )
            feats.append(mean_voxel_features(v.features, v.num_points))
            coords.append(torch.cat([torch.full((len(v.coords), 1), b, dtype=torch.int32), v.coords], dim=1))
        if not sum(len(c) for c in coords):
            raise ValueError("no point of the batch lies inside data.point_range")
        dev = points.device
        return SparseTensor(
            torch.cat(feats).to(dev, points.dtype), torch.cat(coords).to(dev), self.grid_shape, points.shape[0]
        )

    def _in_range(self, points: torch.Tensor) -> torch.Tensor:
        lo = points.new_tensor(self.point_range[:3])
        hi = points.new_tensor(self.point_range[3:])
        xyz = points[..., :3]
        return ((xyz >= lo) & (xyz < hi)).all(dim=-1)

    def _keypoints(self, points: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
        """(B, K, 3) keypoints by furthest point sampling of each scan's in-range points
        (cycled when a scan has fewer than K)."""
        k = self.config["model"]["vsa"]["num_keypoints"]
        out = []
        for b in range(points.shape[0]):
            xyz = points[b, inside[b], :3]
            if not len(xyz):
                xyz = points.new_tensor(self.point_range[:3])[None]
            idx = core_ops().furthest_point_sample(xyz.detach().cpu().float().contiguous(), min(k, len(xyz)))
            idx = idx.to(points.device)
            if len(idx) < k:
                idx = idx[torch.arange(k, device=idx.device) % len(idx)]
            out.append(xyz[idx])
        return torch.stack(out)

    @torch.no_grad()
    def proposals(self, cls_logits, boxes):
        """Per scan: top-scoring anchor boxes after rotated NMS (:func:`rote.geometry.ops.nms`).
        Returns rois (R, 7), labels (R,) 1-based, scores (R,), batch index (R,)."""
        cfg = self.config["model"]["proposal"]["train" if self.training else "test"]
        scores, labels = torch.sigmoid(cls_logits).max(dim=2)

        def boxes_of(b, top):
            bx = boxes[b, top].float()
            return torch.cat([bx[:, :3], bx[:, 3:6].clamp(min=1e-3), bx[:, 6:]], dim=1)

        return nms_proposals(boxes_of, scores, labels, cfg)

    # ---------------------------------------------------------------- forward
    def forward(self, batch: dict):
        points = batch["points"]
        c = 3 + self.num_point_features
        if not isinstance(points, torch.Tensor) or points.dim() != 3 or points.shape[2] != c:
            raise ValueError(
                f"points must be a (B, N, {c}) tensor for this config, got {tuple(getattr(points, 'shape', ()))}"
            )
        if self.training and "gt_boxes" not in batch:
            raise ValueError("training needs batch['gt_boxes'] (B, K, 8)")
        x = self._voxels(points)
        stages, out = self.backbone_3d(x)
        spatial = height_compression(out)
        bev = self.backbone_2d(spatial)
        cls_logits, box_codes, dir_logits = self.anchor_head(bev)
        boxes = self.anchor_head.decode(box_codes.detach(), dir_logits.detach())
        rois, roi_labels, _, index = self.proposals(cls_logits.detach(), boxes)

        inside = self._in_range(points)
        keypoints = self._keypoints(points, inside)
        flat = points[inside]
        raw_index = torch.nonzero(inside)[:, 0]
        feats, before = self.vsa(keypoints, flat[:, :3], flat[:, 3:], stages, spatial, self.bev_stride, raw_index)
        point_logits = self.point_head(before).squeeze(-1)  # (B, K)
        weighted = feats * torch.sigmoid(point_logits)[..., None]  # not detached, as OpenPCDet

        if not self.training:
            cls, codes = self.roi_head(keypoints, weighted, rois, index)
            final = self.roi_head.decode(codes, rois)  # sizes relative to the RoI: its grid scales with it
            return PointRCNN._postprocess(self, final, torch.sigmoid(cls), roi_labels, index, points.shape[0])
        return self._losses(
            batch, cls_logits, box_codes, dir_logits, keypoints, point_logits, weighted, rois, roi_labels, index
        )

    def _losses(
        self, batch, cls_logits, box_codes, dir_logits, keypoints, point_logits, weighted, rois, roi_labels, index
    ):
        from rote.models.losses import sigmoid_focal_loss

        gt_boxes = batch["gt_boxes"].to(cls_logits.device)
        if gt_boxes.dim() != 3 or gt_boxes.shape[0] != cls_logits.shape[0] or gt_boxes.shape[2] != 8:
            raise ValueError(f"gt_boxes must be (B, K, 8), got {tuple(gt_boxes.shape)}")
        labels, targets, matched = self.anchor_head.assign_targets(gt_boxes)
        losses = self.anchor_head.loss(cls_logits, box_codes, dir_logits, labels, targets, matched)

        ph = self.config["model"]["point_head"]
        kp_labels = keypoint_labels(keypoints, gt_boxes, ph["gt_extra_width"])
        fg = (kp_labels > 0).float()
        w = (kp_labels >= 0).float() / fg.sum().clamp(min=1.0)
        losses["point_cls"] = (
            sigmoid_focal_loss(
                point_logits.reshape(-1, 1), fg.reshape(-1, 1), w.reshape(-1), ph["focal_alpha"], ph["focal_gamma"]
            )
            * ph["cls_weight"]
        )

        t = sample_training_rois(self.roi_head, rois, roi_labels, index, gt_boxes, batch.get("generator"))
        cls, codes = self.roi_head(keypoints, weighted, t.rois, t.index)
        losses.update(self.roi_head.loss(cls, codes, t.rois, t.matched, t.iou))
        rpn_fg = losses.pop("rpn_fg")
        losses["loss"] = sum(losses[k] for k in LOSS_KEYS[:-1])
        losses["rpn_fg"] = rpn_fg
        losses["point_fg"] = fg.sum() / fg.shape[0]
        losses["roi_fg"] = (t.iou > self.roi_head.cfg["sampler"]["reg_fg_thresh"]).float().mean()
        return losses

    def results(self, preds: list[dict]) -> list[dict]:
        """Eval outputs -> per scan ``name`` (class names), ``score``, ``boxes_lidar`` as numpy arrays."""
        classes = np.array(self.classes)
        return [
            {
                "name": classes[p["labels"].cpu().numpy() - 1],
                "score": p["scores"].cpu().double().numpy(),
                "boxes_lidar": p["boxes"].cpu().double().numpy(),
            }
            for p in preds
        ]
