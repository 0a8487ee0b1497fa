"""PointRCNN's first stage head: every point is classified into the
foreground classes (one sigmoid each, focal loss) and regresses a box
proposal (point residual coding with class mean sizes).

Targets come from boxes: a point inside a box takes its class; a point inside
the box enlarged by ``gt_extra_width`` but outside the box itself is left out
of the classification loss (the boundary is ambiguous). When the batch carries
PP-scores and FB-S is on, the classification targets pass through
:func:`rote.method.fbs.fbs_targets` (docs/method.md §4); box targets do not
change.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from rote.geometry.boxes import points_in_boxes
from rote.models.box_coding import PointResidualCoder
from rote.models.pointnet2 import MLP


class FCHead(nn.Module):
    """Hidden (Linear + BatchNorm + ReLU) layers, then a plain Linear output, over the last dimension."""

    def __init__(self, in_channels: int, hidden, out_channels: int):
        super().__init__()
        self.hidden = MLP([in_channels, *hidden]) if hidden else None
        self.out = nn.Linear(hidden[-1] if hidden else in_channels, out_channels)

    def forward(self, x):
        return self.out(self.hidden(x) if self.hidden is not None else x)


def fc_layers(in_channels: int, hidden, out_channels: int) -> FCHead:
    return FCHead(in_channels, hidden, out_channels)


def smooth_l1(diff: torch.Tensor, beta: float) -> torch.Tensor:
    a = diff.abs()
    return torch.where(a < beta, 0.5 * a * a / beta, a - 0.5 * beta)


class PointHead(nn.Module):
    def __init__(self, in_channels: int, num_classes: int, cfg: dict, mean_sizes):
        super().__init__()
        self.num_classes = num_classes
        self.cfg = cfg
        self.coder = PointResidualCoder(mean_sizes, cfg["heading_code"])
        self.cls_layers = fc_layers(in_channels, cfg["cls_fc"], num_classes)
        self.reg_layers = fc_layers(in_channels, cfg["reg_fc"], self.coder.code_size)
        # Start with a low foreground probability (focal loss convention).
        nn.init.constant_(self.cls_layers.out.bias, -float(np.log((1 - 0.01) / 0.01)))

    def forward(self, features: torch.Tensor):
        """features (B, N, C) -> class logits (B, N, num_classes), box codes (B, N, 8)."""
        return self.cls_layers(features), self.reg_layers(features)

    # ------------------------------------------------------------------ targets
    def assign_targets(self, xyz: torch.Tensor, gt_boxes: torch.Tensor):
        """xyz (B, N, 3), gt_boxes (B, K, 8) (box, 1-based class; class 0 is
        padding, a negative class an *ignored* box whose points leave the
        classification loss) -> point labels (B, N) int64 (-1 ignore, 0 background, k
        class k), box targets (B, N, 8) (zero off the foreground)."""
        b, n, _ = xyz.shape
        labels = torch.zeros(b, n, dtype=torch.int64)
        matched = torch.zeros(b, n, 7)
        extra = np.asarray(self.cfg["gt_extra_width"], dtype=np.float64)
        xyz_cpu = xyz.detach().cpu().numpy()
        gt_cpu = gt_boxes.detach().cpu().numpy().astype(np.float64)
        for i in range(b):
            ignored = gt_cpu[i][gt_cpu[i][:, 7] < 0]
            gt = gt_cpu[i][gt_cpu[i][:, 7] > 0]
            if len(ignored):
                labels[i, torch.from_numpy(points_in_boxes(xyz_cpu[i], ignored[:, :7]) >= 0)] = -1
            if not len(gt):
                continue
            inside = points_in_boxes(xyz_cpu[i], gt[:, :7])
            big = gt[:, :7].copy()
            big[:, 3:6] += extra
            near = points_in_boxes(xyz_cpu[i], big)
            lab = np.where(inside >= 0, gt[np.maximum(inside, 0), 7].astype(np.int64), 0)
            lab[(inside < 0) & (near >= 0)] = -1
            lab[(inside < 0) & (labels[i].numpy() < 0)] = -1
            labels[i] = torch.from_numpy(lab)
            fg = inside >= 0
            matched[i, torch.from_numpy(fg)] = torch.from_numpy(gt[inside[fg], :7]).float()
        labels = labels.to(xyz.device)
        matched = matched.to(xyz.device)
        fg = labels > 0
        targets = torch.zeros(b, n, self.coder.code_size, device=xyz.device)
        if fg.any():
            targets[fg] = self.coder.encode(matched[fg], xyz[fg], labels[fg] - 1)
        return labels, targets

    # ------------------------------------------------------------------ loss
    def cls_targets(self, labels: torch.Tensor, ppscore: torch.Tensor | None):
        """One-hot targets (B, N, C) and weights (B, N) whose focal-loss sum is
        the normalised loss; FB-S (:func:`rote.method.fbs.fbs_targets`) when
        ``ppscore`` is given."""
        from rote.method.fbs import fbs_targets

        if ppscore is None:  # the usual PointRCNN targets, normalised by the foreground count
            valid = (labels >= 0).float()
            onehot = F.one_hot(labels.clamp(min=0), self.num_classes + 1)[..., 1:].float()
            return onehot, valid / (labels > 0).float().sum().clamp(min=1.0)

        fbs = self.cfg["fbs"]
        lab = labels.detach().cpu().numpy().reshape(-1)
        pps = ppscore.detach().cpu().numpy().astype(np.float32).reshape(-1)
        t, w = fbs_targets(lab, pps, self.num_classes, tau_l=fbs["tau_l"], tau_u=fbs["tau_u"], preset=fbs["preset"])
        shape = labels.shape
        t = torch.as_tensor(np.asarray(t, dtype=np.float32)).reshape(*shape, self.num_classes).to(labels.device)
        w = torch.as_tensor(np.asarray(w, dtype=np.float32)).reshape(shape).to(labels.device)
        return t, w

    def loss(self, cls_logits, box_codes, labels, box_targets, ppscore=None) -> dict:
        from rote.models.losses import sigmoid_focal_loss

        targets, weights = self.cls_targets(labels, ppscore)
        loss_cls = sigmoid_focal_loss(
            cls_logits.reshape(-1, self.num_classes),
            targets.reshape(-1, self.num_classes),
            weights.reshape(-1),
            self.cfg["focal_alpha"],
            self.cfg["focal_gamma"],
        )
        fg = labels > 0
        n_fg = fg.float().sum().clamp(min=1.0)
        diff = (box_codes - box_targets) * fg[..., None].float()
        loss_box = smooth_l1(diff, 1.0 / 9.0).sum() / n_fg
        return {
            "point_cls": loss_cls * self.cfg["cls_weight"],
            "point_box": loss_box * self.cfg["reg_weight"],
            "point_fg": fg.float().sum() / labels.shape[0],
        }
