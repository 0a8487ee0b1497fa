"""PointRCNN's second stage: the points inside each (enlarged) proposal are
pooled, moved to the proposal's canonical frame, encoded by a small
PointNet++ and scored and refined (class-agnostic confidence, residual box
regression with a corner loss).

Sizes are regressed against the class mean size (``size_anchor:
mean_size``, as the original PointRCNN does), not against the proposal's
size: the pooled points are in metres in the proposal's frame and carry no
trace of the proposal's size, so a head asked for ``log(size / roi_size)``
cannot do better than 0 and returns whatever size the proposal had (a
source-trained model then keeps the source's car size on any target).
``size_anchor: roi`` is OpenPCDet's choice.

A head asked for sizes must also be able to see them. Two things make the
size depend on the points (docs/experiments/2026-12-18-roi-size.md):

* ``size_augment``: in training, each sampled RoI's pooled points, the RoI
  and its matched box are scaled together by a random factor per axis, so
  that a size prior cannot fit the targets and only the points' extent can;
* ``extent_bins``: the head's box layers also get the foreground-score
  mass of the pooled points binned along the RoI's own x, y and z axes in
  metres (:func:`extent_histogram`), the object's extent read off directly
  instead of learnt through a max-pooled PointNet++.

Boxes whose size the points cannot show (cut by the camera's field of
view) keep their class, centre and heading targets but no size or corner
loss (``size_weight`` in :meth:`RoIHead.loss`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from rote.geometry.boxes import iou_3d
from rote.models.box_coding import RoIResidualCoder, box_corners, limit_period, rotate_z, to_canonical
from rote.models.point_head import fc_layers, smooth_l1
from rote.models.pointnet2 import SetAbstraction, core_ops, gather_points, shared_mlp

SIZE_ANCHORS = ("mean_size", "roi")


def extent_histogram(local, scores, bins):
    """What the box layers see of an object's extent: `local` (R, S, 3)
    pooled points in the RoI's frame, `scores` (R, S) their foreground
    probability, `bins` [[lo, hi, n] for x, y, z] in metres. Returns
    (R, n_x + n_y + n_z + 1): per axis the share of the RoI's foreground
    score in each bin (points beyond an axis' range fall into its end
    bins), then the mean foreground score of the RoI's points."""
    w = scores.clamp(min=0.0)
    total = w.sum(dim=1, keepdim=True)
    parts = []
    for axis, (lo, hi, n) in enumerate(bins):
        n = int(n)
        pos = ((local[..., axis] - lo) / (hi - lo) * n).floor().clamp(0, n - 1).long()
        parts.append(local.new_zeros(local.shape[0], n).scatter_add_(1, pos, w) / total.clamp(min=1e-6))
    parts.append(total / local.shape[1])
    return torch.cat(parts, dim=1)


def random_axis_scales(n, ranges, generator=None, device=None):
    """(n, 3) factors, log-uniform in each axis' [lo, hi] of `ranges`."""
    lo = torch.tensor([math.log(r[0]) for r in ranges])
    hi = torch.tensor([math.log(r[1]) for r in ranges])
    u = torch.rand(n, 3, generator=generator)
    return torch.exp(lo + u * (hi - lo)).to(device)


# Width of the layer that encodes the extent histogram for the box layers.
EXTENT_CHANNELS = 64
# RoIs encoded at a time in evaluation on a CPU (see RoIHead.forward).
EVAL_CHUNK_ON_CPU = 64


class RoIHead(nn.Module):
    def __init__(self, point_channels: int, cfg: dict, mean_sizes=None):
        super().__init__()
        self.cfg = cfg
        if cfg["size_anchor"] == "mean_size":
            if mean_sizes is None:
                raise ValueError("roi_head.size_anchor 'mean_size' needs the classes' mean sizes")
            self.register_buffer("mean_sizes", torch.as_tensor(mean_sizes, dtype=torch.float32), persistent=False)
        else:
            self.mean_sizes = None
        bn = cfg["use_bn"]
        up = cfg["xyz_up"]
        self.xyz_up = shared_mlp([5, *up], bn=bn)
        self.merge_down = shared_mlp([up[-1] + point_channels, up[-1]], bn=bn)
        self.sa = nn.ModuleList()
        c = up[-1]
        for level in cfg["sa"]:
            sa = SetAbstraction(level["npoint"], [level["radius"]], [level["nsample"]], c, [level["mlp"]], bn=bn)
            self.sa.append(sa)
            c = sa.out_channels
        self.cls_layers = fc_layers(c, cfg["cls_fc"], 1)
        self.extent_bins = [list(b) for b in cfg["extent_bins"]]
        if self.extent_bins:
            n_extent = sum(int(b[2]) for b in self.extent_bins) + 1
            self.extent_fc = shared_mlp([n_extent, EXTENT_CHANNELS], bn=bn)
            c_reg = c + EXTENT_CHANNELS
        else:
            self.extent_fc = None
            c_reg = c
        self.reg_layers = fc_layers(c_reg, cfg["reg_fc"], RoIResidualCoder.code_size)
        nn.init.normal_(self.reg_layers.out.weight, std=0.001)
        nn.init.zeros_(self.reg_layers.out.bias)
        self.dropout = nn.Dropout(cfg["dropout"]) if cfg["dropout"] > 0 else nn.Identity()

    def size_anchors(self, rois, labels):
        """What box sizes are regressed against: (R, 3) class mean sizes of
        the RoIs' 1-based labels, or None for the RoIs' own sizes."""
        if self.mean_sizes is None:
            return None
        return self.mean_sizes.to(rois.device)[labels.long() - 1]

    # ------------------------------------------------------------------ pooling
    def pool(self, xyz, point_features, point_scores, rois, batch_index):
        """Points of each RoI in its canonical frame, with (score, depth,
        features): returns (R, S, 3) xyz, (R, S, 2 + C) features, (R,) empty."""
        s = self.cfg["num_points"]
        ops = core_ops()
        depth = xyz.norm(dim=2) / self.cfg["depth_normalizer"] - 0.5
        extra = torch.cat([point_scores[..., None], depth[..., None], point_features], dim=2)
        r = rois.shape[0]
        pooled_xyz = xyz.new_zeros(r, s, 3)
        pooled_feat = xyz.new_zeros(r, s, extra.shape[2])
        empty = torch.zeros(r, dtype=torch.bool, device=xyz.device)
        for b in range(xyz.shape[0]):
            sel = torch.nonzero(batch_index == b).flatten()
            if not len(sel):
                continue
            idx, emp = ops.roi_pool_indices(
                xyz[b].detach().cpu().float().contiguous(),
                rois[sel].detach().cpu().float().contiguous(),
                s,
                enlarge=self.cfg["pool_extra_width"],
            )
            idx = idx.to(xyz.device)
            pooled_xyz[sel] = gather_points(xyz[b : b + 1], idx[None])[0]
            pooled_feat[sel] = gather_points(extra[b : b + 1], idx[None])[0]
            empty[sel] = emp.to(xyz.device)
        local = rotate_z(pooled_xyz - rois[:, None, 0:3], -rois[:, 6])
        keep = (~empty).to(local.dtype)
        local = local * keep[:, None, None]
        pooled_feat = pooled_feat * keep[:, None, None]
        return local, pooled_feat, empty

    def forward(self, xyz, point_features, point_scores, rois, batch_index, scales=None):
        """-> confidence logits (R,), box codes (R, 7) relative to the RoIs.
        `scales` (R, 3), in training: each RoI's pooled points are scaled by
        its factors (``size_augment``; :meth:`loss` scales the RoI and its
        target alike)."""
        local, feats, _ = self.pool(xyz, point_features, point_scores.detach(), rois, batch_index)
        if scales is not None:
            local = local * scales[:, None, :]
        if self.training or local.device.type != "cpu" or len(local) <= EVAL_CHUNK_ON_CPU:
            return self._encode(local, feats)
        # Each RoI is encoded on its own once batch norm uses its running
        # statistics, so chunks give the same result (up to float rounding),
        # and on a CPU they stay in cache: 1,024 test RoIs run 3x faster in
        # chunks of 64.
        parts = [
            self._encode(local[i : i + EVAL_CHUNK_ON_CPU], feats[i : i + EVAL_CHUNK_ON_CPU])
            for i in range(0, len(local), EVAL_CHUNK_ON_CPU)
        ]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])

    def training_scales(self, n, generator=None, device=None):
        """(n, 3) random per-axis factors of ``size_augment``, or None when it is off."""
        ranges = self.cfg["size_augment"]
        if not ranges or all(lo == hi == 1.0 for lo, hi in ranges):
            return None
        return random_axis_scales(n, ranges, generator, device)

    def _encode(self, local, feats):
        """Pooled points (R, S, 3) and their features -> (logits, codes)."""
        geometry = torch.cat([local, feats[..., :2]], dim=2)  # (R, S, 5)
        f = self.merge_down(torch.cat([self.xyz_up(geometry), feats[..., 2:]], dim=2))
        pts = local
        for sa in self.sa:
            pts, f, _ = sa(pts, f)
        f = self.dropout(f)
        logits = self.cls_layers(f).reshape(-1)
        if self.extent_fc is not None:
            extent = extent_histogram(local, feats[..., 0], self.extent_bins)
            f = torch.cat([f, self.extent_fc(extent.reshape(*f.shape[:-1], -1))], dim=-1)
        return logits, self.reg_layers(f).reshape(-1, RoIResidualCoder.code_size)

    # ------------------------------------------------------------------ targets
    def sample(self, rois, roi_labels, gt_boxes, generator=None, size_weight=None):
        """Training RoIs of one scan: ``roi_per_image`` of them, up to
        ``fg_ratio`` foreground (3D IoU with a same-class box >= the
        foreground threshold), the rest background, hard (IoU in
        [bg_lo, reg_fg)) before easy. `size_weight` (K,): each ground-truth
        box's weight in the size losses (default 1). Returns rois, labels,
        their matched ground truth (zeros when none), IoU and the matched
        boxes' size weights."""
        c = self.cfg["sampler"]
        n_rois = c["roi_per_image"]
        weight = gt_boxes.new_ones(len(gt_boxes)) if size_weight is None else size_weight.to(gt_boxes.dtype)
        real = gt_boxes[:, 7] > 0
        gt, weight = gt_boxes[real], weight[real]
        if c["gt_jitter_rois"] > 0 and len(gt):
            rois, roi_labels = self._with_jittered_gt(rois, roi_labels, gt, c["gt_jitter_rois"], generator)
        if len(gt):
            iou = (
                torch.from_numpy(
                    iou_3d(rois.detach().cpu().double().numpy(), gt[:, :7].detach().cpu().double().numpy())
                )
                .float()
                .to(rois.device)
            )
            iou[roi_labels[:, None] != gt[None, :, 7].long()] = 0.0
            max_iou, assign = iou.max(dim=1)
        else:
            max_iou = rois.new_zeros(len(rois))
            assign = torch.zeros(len(rois), dtype=torch.int64, device=rois.device)
        fg_thresh = min(c["reg_fg_thresh"], c["cls_fg_thresh"])
        # An RoI on an ignored box (ST3D's uncertain pseudo-labels) is
        # neither foreground nor background: it is never sampled as either.
        near_ignored = _near_boxes(rois, gt_boxes[gt_boxes[:, 7] < 0], c["cls_bg_thresh_lo"])
        fg = torch.nonzero(max_iou >= fg_thresh).flatten()
        hard = torch.nonzero(
            (max_iou < c["reg_fg_thresh"]) & (max_iou >= c["cls_bg_thresh_lo"]) & ~near_ignored
        ).flatten()
        easy = torch.nonzero((max_iou < c["cls_bg_thresh_lo"]) & ~near_ignored).flatten()

        def pick(idx, k):
            if k <= 0 or not len(idx):
                return idx[:0]
            if len(idx) >= k:
                return idx[torch.randperm(len(idx), generator=generator)[:k].to(idx.device)]
            return idx[torch.randint(len(idx), (k,), generator=generator).to(idx.device)]

        n_fg = min(int(round(c["fg_ratio"] * n_rois)), len(fg))
        if not len(hard) and not len(easy):
            chosen = pick(fg, n_rois)
        else:
            n_bg = n_rois - n_fg
            n_hard = int(n_bg * c["hard_bg_ratio"]) if len(easy) else n_bg
            if not len(hard):
                n_hard = 0
            chosen = torch.cat([pick(fg, n_fg), pick(hard, n_hard), pick(easy, n_bg - n_hard)])
        matched = gt[assign[chosen], :7] if len(gt) else rois.new_zeros(len(chosen), 7)
        matched_weight = weight[assign[chosen]] if len(gt) else rois.new_ones(len(chosen))
        return rois[chosen], roi_labels[chosen], matched, max_iou[chosen], matched_weight

    def _with_jittered_gt(self, rois, roi_labels, gt, copies, generator):
        g = gt.repeat(copies, 1)
        noise = torch.randn(len(g), 7, generator=generator).to(g.device)
        j = g[:, :7].clone()
        j[:, 0:3] += noise[:, 0:3] * 0.15 * g[:, 3:6].clamp(max=2.0)
        j[:, 3:6] *= torch.exp(noise[:, 3:6] * 0.08)
        j[:, 6] += noise[:, 6] * 0.15
        return torch.cat([rois, j]), torch.cat([roi_labels, g[:, 7].long()])

    # ------------------------------------------------------------------ loss
    def loss(self, cls_logits, codes, rois, matched, iou, size_anchors=None, scales=None, size_weight=None) -> dict:
        """Confidence, box-code and corner losses of sampled RoIs. `scales`
        (R, 3): the factors their pooled points were scaled by (the RoI and
        its target are scaled alike); `size_weight` (R,): 0 for a matched box
        whose size the points cannot show (no size code or corner loss)."""
        c = self.cfg["sampler"]
        labels = (iou > c["cls_fg_thresh"]).float()
        valid = ((iou > c["cls_fg_thresh"]) | (iou < c["cls_bg_thresh"])).float()
        bce = F.binary_cross_entropy_with_logits(cls_logits, labels, reduction="none")
        loss_cls = (bce * valid).sum() / valid.sum().clamp(min=1.0)
        fg = iou > c["reg_fg_thresh"]
        zero = cls_logits.sum() * 0.0
        if not fg.any():
            return {"rcnn_cls": loss_cls * self.cfg["cls_weight"], "rcnn_box": zero, "rcnn_corner": zero}
        target_box, roi = canonical_targets(matched[fg], rois[fg], None if scales is None else scales[fg])
        a = None if size_anchors is None else size_anchors[fg]
        w = codes.new_ones(len(roi)) if size_weight is None else size_weight[fg].to(codes.dtype)
        code_weight = torch.ones_like(codes[fg])
        code_weight[:, 3:6] = w[:, None]
        target = RoIResidualCoder.encode(target_box, roi, a)
        loss_box = (smooth_l1(codes[fg] - target, 1.0 / 9.0) * code_weight).sum() / len(roi)
        # Corners in the RoI's frame (the distance between corners does not
        # depend on the frame), against the target and its opposite heading.
        corners = box_corners(RoIResidualCoder.decode(codes[fg], roi, a))
        flipped = target_box.clone()
        flipped[:, 6] += math.pi
        d = torch.minimum((corners - box_corners(target_box)).norm(dim=2), (corners - box_corners(flipped)).norm(dim=2))
        loss_corner = (smooth_l1(d, 1.0).mean(dim=1) * w).sum() / len(roi)
        return {
            "rcnn_cls": loss_cls * self.cfg["cls_weight"],
            "rcnn_box": loss_box * self.cfg["reg_weight"],
            "rcnn_corner": loss_corner * self.cfg["corner_weight"],
        }

    def decode(self, codes, rois, labels):
        return RoIResidualCoder.decode(codes, rois, self.size_anchors(rois, labels))


def _near_boxes(rois, boxes, min_iou):
    """(R,) bool: the RoIs whose 3D IoU with any of `boxes` (K, >= 7) is at least `min_iou`."""
    if not len(boxes) or not len(rois):
        return torch.zeros(len(rois), dtype=torch.bool, device=rois.device)
    iou = iou_3d(rois.detach().cpu().double().numpy(), boxes[:, :7].detach().cpu().double().numpy())
    return torch.from_numpy(iou.max(axis=1) >= min_iou).to(rois.device)


def canonical_targets(matched, rois, scales=None):
    """The matched boxes (N, 7) and the RoIs (N, 7) in each RoI's canonical
    frame (RoI centre at the origin, heading 0), the box's heading folded
    into [-pi/2, pi/2] (the opposite heading is as good a box), both scaled
    per axis by `scales` (N, 3) when given: the targets of pooled points
    scaled by the same factors."""
    box = to_canonical(matched, rois)
    flip = box[:, 6].abs() > math.pi / 2
    box[:, 6] = limit_period(box[:, 6] + flip.to(box.dtype) * math.pi)
    roi = torch.zeros_like(rois)
    roi[:, 3:6] = rois[:, 3:6]
    if scales is not None:
        box = torch.cat([box[:, 0:3] * scales, box[:, 3:6] * scales, box[:, 6:7]], dim=1)
        roi[:, 3:6] = roi[:, 3:6] * scales
    return box, roi
