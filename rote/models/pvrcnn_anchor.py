"""PV-RCNN's anchor head (OpenPCDet's AnchorHeadSingle): per-class anchors at
every BEV cell, IoU-based assignment, residual box coding, a direction
classifier, focal loss for the classes and smooth-L1 for the boxes.

Anchor layout: ``anchors`` is (H, W, A, 7) with H along y, W along x and
A = classes x rotations, class-major (class 0 at every rotation, then class 1,
...). Anchor centres span the point range corner to corner (OpenPCDet's
``align_center: False``); an anchor's z is its class's bottom height plus
half its height.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rote.geometry.boxes import iou_bev
from rote.models.box_coding import limit_period
from rote.models.point_head import smooth_l1


class ResidualCoder:
    """OpenPCDet's ResidualCoder: centre offsets over the anchor's BEV
    diagonal (z over its height), log size ratios, heading difference. 7
    numbers per box."""

    code_size = 7

    @staticmethod
    def encode(boxes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        diag = torch.sqrt(anchors[:, 3] ** 2 + anchors[:, 4] ** 2)
        return torch.stack(
            [
                (boxes[:, 0] - anchors[:, 0]) / diag,
                (boxes[:, 1] - anchors[:, 1]) / diag,
                (boxes[:, 2] - anchors[:, 2]) / anchors[:, 5],
                torch.log(boxes[:, 3] / anchors[:, 3]),
                torch.log(boxes[:, 4] / anchors[:, 4]),
                torch.log(boxes[:, 5] / anchors[:, 5]),
                boxes[:, 6] - anchors[:, 6],
            ],
            dim=1,
        )

    @staticmethod
    def decode(codes: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        diag = torch.sqrt(anchors[..., 3] ** 2 + anchors[..., 4] ** 2)
        xyz = torch.stack(
            [
                codes[..., 0] * diag + anchors[..., 0],
                codes[..., 1] * diag + anchors[..., 1],
                codes[..., 2] * anchors[..., 5] + anchors[..., 2],
            ],
            dim=-1,
        )
        size = torch.exp(codes[..., 3:6].clamp(max=6.0)) * anchors[..., 3:6]
        return torch.cat([xyz, size, (codes[..., 6] + anchors[..., 6])[..., None]], dim=-1)


def make_anchors(anchor_cfgs, rotations, point_range, height: int, width: int) -> torch.Tensor:
    """(H, W, A, 7) anchors, A = len(anchor_cfgs) * len(rotations), class-major."""
    x0, y0, _, x1, y1, _ = (float(v) for v in point_range)
    xs = torch.linspace(x0, x1, width) if width > 1 else torch.tensor([(x0 + x1) / 2])
    ys = torch.linspace(y0, y1, height) if height > 1 else torch.tensor([(y0 + y1) / 2])
    per = []
    for a in anchor_cfgs:
        dx, dy, dz = (float(v) for v in a["size"])
        for rot in rotations:
            per.append([dx, dy, dz, float(rot), float(a["bottom"]) + dz / 2])
    spec = torch.tensor(per)  # (A, 5): size, rotation, centre z
    n = len(per)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    anchors = torch.zeros(height, width, n, 7)
    anchors[..., 0] = gx[..., None]
    anchors[..., 1] = gy[..., None]
    anchors[..., 2] = spec[:, 4]
    anchors[..., 3:6] = spec[:, 0:3]
    anchors[..., 6] = spec[:, 3]
    return anchors


def assign_class(anchors: np.ndarray, gt: np.ndarray, matched: float, unmatched: float):
    """OpenPCDet's AxisAlignedTargetAssigner for the anchors and boxes of one
    class (no sampling), with the rotated BEV IoU of :func:`rote.geometry.boxes.iou_bev`.

    Returns ``(labels, gt_index)``: int64 (N,) labels 1 (foreground), 0
    (background), -1 (ignored: IoU between the thresholds); and the matched
    box of each foreground anchor (-1 elsewhere). An anchor is foreground
    when its best IoU reaches ``matched`` or when it is (one of) a box's best
    anchors with a nonzero IoU; background when its best IoU is below
    ``unmatched``.
    """
    n = len(anchors)
    labels = np.full(n, -1, dtype=np.int64)
    gt_index = np.full(n, -1, dtype=np.int64)
    if not len(gt) or not n:
        labels[:] = 0
        return labels, gt_index
    overlap = iou_bev(anchors, gt)  # (N, G)
    best_gt = overlap.argmax(axis=1)
    best_iou = overlap[np.arange(n), best_gt]
    gt_best = overlap.max(axis=0)
    gt_best[gt_best == 0] = -1.0  # a box without overlapping anchors forces none
    forced = np.nonzero((overlap == gt_best[None, :]).any(axis=1))[0]
    labels[forced] = 1
    labels[best_iou >= matched] = 1
    fg = labels > 0
    labels[best_iou < unmatched] = 0
    labels[forced] = 1
    gt_index[fg] = best_gt[fg]
    return labels, gt_index


class AnchorHead(nn.Module):
    def __init__(self, in_channels: int, classes, cfg: dict, point_range, bev_shape):
        super().__init__()
        self.cfg = cfg
        self.num_classes = len(classes)
        by_name = {a["name"]: a for a in cfg["anchors"]}
        missing = [c for c in classes if c not in by_name]
        if missing:
            raise ValueError(f"config: model.anchor_head.anchors has no anchor for class {missing[0]!r}")
        self.anchor_cfgs = [by_name[c] for c in classes]
        self.num_rot = len(cfg["rotations"])
        self.num_anchors = self.num_classes * self.num_rot
        self.num_dir_bins = int(cfg["num_dir_bins"])
        self.register_buffer(
            "anchors", make_anchors(self.anchor_cfgs, cfg["rotations"], point_range, *bev_shape), persistent=False
        )
        self.conv_cls = nn.Conv2d(in_channels, self.num_anchors * self.num_classes, 1)
        self.conv_box = nn.Conv2d(in_channels, self.num_anchors * ResidualCoder.code_size, 1)
        self.conv_dir = nn.Conv2d(in_channels, self.num_anchors * self.num_dir_bins, 1)
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - 0.01) / 0.01))
        nn.init.normal_(self.conv_box.weight, mean=0.0, std=0.001)
        nn.init.zeros_(self.conv_box.bias)

    def forward(self, bev: torch.Tensor):
        """bev (B, C, H, W) -> class logits (B, N, classes), box codes (B, N, 7),
        direction logits (B, N, bins), N = H * W * A in the anchors' order."""
        b = bev.shape[0]

        def flat(x, k):
            return x.permute(0, 2, 3, 1).reshape(b, -1, k)

        return (
            flat(self.conv_cls(bev), self.num_classes),
            flat(self.conv_box(bev), ResidualCoder.code_size),
            flat(self.conv_dir(bev), self.num_dir_bins),
        )

    def anchor_class(self) -> torch.Tensor:
        """(N,) 0-based class of each flattened anchor."""
        a = torch.arange(self.num_anchors, device=self.anchors.device) // self.num_rot
        return a.repeat(self.anchors.shape[0] * self.anchors.shape[1])

    # ------------------------------------------------------------------ targets
    def assign_targets(self, gt_boxes: torch.Tensor):
        """gt_boxes (B, K, 8) (1-based class, 0 padding) -> labels (B, N) int64
        (-1 ignored, 0 background, k class k), box targets (B, N, 7), the
        matched boxes (B, N, 7) (zeros off the foreground)."""
        flat = self.anchors.reshape(-1, 7)
        anchors = flat.detach().cpu().double().numpy()
        cls_of = self.anchor_class().cpu().numpy()
        gt_all = gt_boxes.detach().cpu().double().numpy()
        b, n = gt_all.shape[0], len(anchors)
        labels = np.zeros((b, n), dtype=np.int64)
        matched = np.zeros((b, n, 7))
        for i in range(b):
            for c, acfg in enumerate(self.anchor_cfgs):
                sel = np.nonzero(cls_of == c)[0]
                gt = gt_all[i][gt_all[i][:, 7] == c + 1, :7]
                lab, idx = assign_class(anchors[sel], gt, acfg["matched"], acfg["unmatched"])
                labels[i, sel] = np.where(lab > 0, c + 1, lab)
                fg = lab > 0
                matched[i, sel[fg]] = gt[idx[fg]]
        dev = gt_boxes.device
        labels = torch.from_numpy(labels).to(dev)
        matched = torch.from_numpy(matched).float().to(dev)
        targets = torch.zeros(b, n, 7, device=dev)
        fg = labels > 0
        if fg.any():
            targets[fg] = ResidualCoder.encode(matched[fg], flat.to(dev)[None].expand(b, -1, -1)[fg])
        return labels, targets, matched

    def _dir_targets(self, matched: torch.Tensor) -> torch.Tensor:
        period = 2 * math.pi / self.num_dir_bins
        rot = limit_period(matched[..., 6] - self.cfg["dir_offset"], 0.0, 2 * math.pi)
        return torch.floor(rot / period).long().clamp(0, self.num_dir_bins - 1)

    # ------------------------------------------------------------------ loss
    def loss(self, cls_logits, box_codes, dir_logits, labels, box_targets, matched) -> dict:
        from rote.models.losses import sigmoid_focal_loss

        b = labels.shape[0]
        fg = (labels > 0).float()
        care = (labels >= 0).float()
        norm = fg.sum(dim=1, keepdim=True).clamp(min=1.0)
        onehot = F.one_hot(labels.clamp(min=0), self.num_classes + 1)[..., 1:].float()
        loss_cls = (
            sigmoid_focal_loss(
                cls_logits.reshape(-1, self.num_classes),
                onehot.reshape(-1, self.num_classes),
                (care / norm).reshape(-1),
                self.cfg["focal_alpha"],
                self.cfg["focal_gamma"],
            )
            / b
        )
        # The sine of the heading difference, as OpenPCDet's add_sin_difference.
        p, t = box_codes[..., 6], box_targets[..., 6]
        pred = torch.cat([box_codes[..., :6], (torch.sin(p) * torch.cos(t))[..., None]], dim=-1)
        target = torch.cat([box_targets[..., :6], (torch.cos(p) * torch.sin(t))[..., None]], dim=-1)
        w = (fg / norm)[..., None]
        loss_box = (smooth_l1(pred - target, 1.0 / 9.0) * w).sum() / b
        dir_t = self._dir_targets(matched)
        ce = F.cross_entropy(dir_logits.reshape(-1, self.num_dir_bins), dir_t.reshape(-1), reduction="none")
        loss_dir = (ce * (fg / norm).reshape(-1)).sum() / b
        return {
            "rpn_cls": loss_cls * self.cfg["cls_weight"],
            "rpn_box": loss_box * self.cfg["loc_weight"],
            "rpn_dir": loss_dir * self.cfg["dir_weight"],
            "rpn_fg": fg.sum() / b,
        }

    # ------------------------------------------------------------------ boxes
    def decode(self, box_codes: torch.Tensor, dir_logits: torch.Tensor) -> torch.Tensor:
        """(B, N, 7) codes and (B, N, bins) direction logits -> LiDAR boxes (B, N, 7)."""
        anchors = self.anchors.reshape(1, -1, 7).to(box_codes.dtype)
        boxes = ResidualCoder.decode(box_codes, anchors)
        period = 2 * math.pi / self.num_dir_bins
        bins = dir_logits.argmax(dim=-1)
        rot = limit_period(boxes[..., 6] - self.cfg["dir_offset"], self.cfg["dir_limit_offset"], period)
        heading = rot + self.cfg["dir_offset"] + period * bins.to(boxes.dtype)
        return torch.cat([boxes[..., :6], heading[..., None]], dim=-1)
