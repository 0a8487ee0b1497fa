"""PointRCNN (Shi, Wang and Li, CVPR 2019) on rote's core.

Stage one: a PointNet++ (MSG) backbone gives every point a feature; the
point head classifies points into the foreground classes and regresses a box
from each; the boxes of the highest-scoring points survive a rotated NMS as
proposals. Stage two pools the points of each proposal, moves them into its
canonical frame and refines the box and its confidence.

``model(batch)`` takes a collated batch (:func:`rote.training.data.collate`):

* ``points`` (B, N, 3 + F) float: xyz in the LiDAR frame (+ intensity when
  the config uses it);
* ``gt_boxes`` (B, K, 8): boxes plus 1-based class (0 = padding) -- training;
* ``ppscore`` (B, N), optional: turns FB-S on in the point head's loss.

In training mode it returns a dict of losses (``loss`` is their sum); in eval
mode a list with one dict per scan: ``boxes`` (D, 7), ``scores`` (D,),
``labels`` (D,) 1-based class indices into ``model.classes``.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import torch
from torch import nn

from rote.models.config import load_config
from rote.models.point_head import PointHead
from rote.models.pointnet2 import PointNet2MSG, core_ops
from rote.models.roi_head import RoIHead


def nms_proposals(boxes_of, scores, labels, cfg):
    """Per scan b: the `nms_pre` top-scoring candidates, whose boxes
    ``boxes_of(b, top)`` gives, through rotated BEV NMS, at most `nms_post`
    kept. Returns rois (R, 7), labels (R,) 1-based, scores (R,), batch index (R,)."""
    rois, roi_labels, roi_scores, index = [], [], [], []
    for b in range(scores.shape[0]):
        s = scores[b]
        top = torch.topk(s, min(cfg["nms_pre"], len(s))).indices
        boxes = boxes_of(b, top)
        keep = core_ops().nms(
            boxes.detach().cpu().double(), s[top].detach().cpu().double(), cfg["nms_thresh"], max_keep=cfg["nms_post"]
        )
        keep = torch.as_tensor(keep, dtype=torch.int64).to(boxes.device)
        rois.append(boxes[keep])
        roi_labels.append(labels[b, top][keep] + 1)
        roi_scores.append(s[top][keep])
        index.append(torch.full((len(keep),), b, dtype=torch.int64, device=boxes.device))
    return torch.cat(rois), torch.cat(roi_labels), torch.cat(roi_scores), torch.cat(index)


class TrainingRoIs(NamedTuple):
    """The RoIs that train stage two, over a batch."""

    rois: torch.Tensor  # (S, 7)
    labels: torch.Tensor  # (S,) 1-based
    matched: torch.Tensor  # (S, 7) matched ground truth (zeros when none)
    iou: torch.Tensor  # (S,) 3D IoU with it
    size_weight: torch.Tensor  # (S,) the matched box's weight in the size losses
    index: torch.Tensor  # (S,) batch index


def sample_training_rois(roi_head, rois, roi_labels, index, gt_boxes, generator, gt_size_weight=None):
    """Per scan, the RoIs that train stage two (``roi_head.sample``), joined
    into a :class:`TrainingRoIs`. `gt_size_weight` (B, K): each ground-truth
    box's weight in the size losses (default 1)."""
    sampled = [
        roi_head.sample(
            rois[index == b],
            roi_labels[index == b],
            gt_boxes[b],
            generator,
            None if gt_size_weight is None else gt_size_weight[b],
        )
        for b in range(gt_boxes.shape[0])
    ]
    s_rois = torch.cat([s[0] for s in sampled])
    s_index = torch.cat(
        [torch.full((len(s[0]),), b, dtype=torch.int64, device=s_rois.device) for b, s in enumerate(sampled)]
    )
    return TrainingRoIs(s_rois, *(torch.cat([s[k] for s in sampled]) for k in range(1, 5)), s_index)


class Checkpointed:
    """checkpoint() / from_checkpoint() of a detector whose class names its
    ``checkpoint_format``: its config, weights and format in one dict."""

    checkpoint_format: str

    def checkpoint(self) -> dict:
        return {"config": copy.deepcopy(self.config), "model": self.state_dict(), "format": self.checkpoint_format}

    @classmethod
    def from_checkpoint(cls, ckpt, map_location="cpu", trust=False):
        """A model from a checkpoint dict or file (``rote train`` writes them;
        `trust`: see :func:`read_checkpoint`)."""
        ckpt = checkpoint_of_format(ckpt, cls.checkpoint_format, map_location, trust)
        model = cls(ckpt["config"])
        model.load_state_dict(ckpt["model"])
        return model


class PointRCNN(Checkpointed, nn.Module):
    checkpoint_format = "rote.PointRCNN/1"

    def __init__(self, config="small"):
        super().__init__()
        self.config = load_config(config)
        m = self.config["model"]
        self.classes = list(m["classes"])
        self.num_point_features = 1 if self.config["data"]["use_intensity"] else 0
        self.backbone = PointNet2MSG(self.num_point_features, m["backbone"]["sa"], m["backbone"]["fp"])
        self.point_head = PointHead(self.backbone.out_channels, len(self.classes), m["point_head"], m["mean_sizes"])
        self.roi_head = RoIHead(self.backbone.out_channels, m["roi_head"], m["mean_sizes"])

    # ------------------------------------------------------------------ stage one
    def _stage_one(self, points):
        xyz = points[..., :3].contiguous()
        feats = points[..., 3:].contiguous() if self.num_point_features else None
        point_features = self.backbone(xyz, feats)
        cls_logits, box_codes = self.point_head(point_features)
        return xyz, point_features, cls_logits, box_codes

    @torch.no_grad()
    def proposals(self, xyz, cls_logits, box_codes):
        """Per scan: the boxes of the top-scoring points after rotated NMS.
        Returns rois (R, 7), labels (R,) 1-based, scores (R,), batch index (R,)."""
        cfg = self.config["model"]["proposal"]["train" if self.training else "test"]
        scores, labels = torch.sigmoid(cls_logits).max(dim=2)
        return nms_proposals(
            lambda b, top: self.point_head.coder.decode(box_codes[b, top].float(), xyz[b, top], labels[b, top]),
            scores,
            labels,
            cfg,
        )

    # ------------------------------------------------------------------ forward
    def forward(self, batch: dict):
        points = batch["points"]
        if points.dim() != 3 or points.shape[2] != 3 + self.num_point_features:
            raise ValueError(
                f"points must be (B, N, {3 + self.num_point_features}) for this config, got {tuple(points.shape)}"
            )
        stage_one = self._stage_one(points)
        if not self.training:
            return self.detect(*stage_one)
        xyz, point_features, cls_logits, box_codes = stage_one
        point_scores = torch.sigmoid(cls_logits).amax(dim=2)
        rois, roi_labels, roi_scores, index = self.proposals(xyz, cls_logits.detach(), box_codes.detach())
        return self._losses(batch, xyz, point_features, point_scores, cls_logits, box_codes, rois, roi_labels, index)

    def detect(self, xyz, point_features, cls_logits, box_codes):
        """Stage two and post-processing on stage one's outputs (eval mode):
        per scan, a dict of boxes (LiDAR frame), scores and 1-based labels."""
        point_scores = torch.sigmoid(cls_logits).amax(dim=2)
        rois, roi_labels, roi_scores, index = self.proposals(xyz, cls_logits, box_codes)
        cls, codes = self.roi_head(xyz, point_features, point_scores, rois, index)
        boxes = self.roi_head.decode(codes, rois, roi_labels)
        for _ in range(int(self.config["model"]["roi_head"]["refine_passes"]) - 1):
            # The refined boxes as RoIs once more; the first pass's scores are kept.
            _, codes = self.roi_head(xyz, point_features, point_scores, boxes, index)
            boxes = self.roi_head.decode(codes, boxes, roi_labels)
        return self._postprocess(boxes, torch.sigmoid(cls), roi_labels, index, xyz.shape[0])

    def _losses(self, batch, xyz, point_features, point_scores, cls_logits, box_codes, rois, roi_labels, index):
        gt_boxes = batch["gt_boxes"].to(xyz.device)
        labels, box_targets = self.point_head.assign_targets(xyz, gt_boxes)
        losses = self.point_head.loss(cls_logits, box_codes, labels, box_targets, batch.get("ppscore"))
        weight = batch.get("gt_size_weight")
        t = sample_training_rois(
            self.roi_head,
            rois,
            roi_labels,
            index,
            gt_boxes,
            batch.get("generator"),
            None if weight is None else weight.to(xyz.device),
        )
        scales = self.roi_head.training_scales(len(t.rois), batch.get("generator"), xyz.device)
        cls, codes = self.roi_head(xyz, point_features, point_scores, t.rois, t.index, scales=scales)
        losses.update(
            self.roi_head.loss(
                cls,
                codes,
                t.rois,
                t.matched,
                t.iou,
                self.roi_head.size_anchors(t.rois, t.labels),
                scales,
                t.size_weight,
            )
        )
        fg_point = losses.pop("point_fg")
        total = sum(losses.values())
        losses["loss"] = total
        losses["point_fg"] = fg_point
        losses["roi_fg"] = (t.iou > self.roi_head.cfg["sampler"]["reg_fg_thresh"]).float().mean()
        return losses

    def _postprocess(self, boxes, scores, labels, index, batch_size):
        post = self.config["model"]["post"]
        out = []
        for b in range(batch_size):
            sel = (index == b) & (scores >= post["score_thresh"])
            bx, sc, lb = boxes[sel], scores[sel], labels[sel]
            if len(bx):
                keep = torch.as_tensor(
                    core_ops().nms(
                        bx.detach().cpu().double(),
                        sc.detach().cpu().double(),
                        post["nms_thresh"],
                        max_keep=post["max_boxes"],
                    ),
                    dtype=torch.int64,
                )
                keep = keep.to(bx.device)
                bx, sc, lb = bx[keep], sc[keep], lb[keep]
            out.append({"boxes": bx.detach(), "scores": sc.detach(), "labels": lb.detach()})
        return out


FORMAT = PointRCNN.checkpoint_format


def read_checkpoint(path, map_location="cpu", trust=False) -> dict:
    """The dict of a checkpoint file, of whichever rote detector (its ``format`` says which).

    Read with ``torch.load(weights_only=True)``, so no code from the file
    runs; a file that needs more (an old or foreign checkpoint holding other
    objects) is a ValueError naming it. `trust` loads such a file with
    ``weights_only=False`` (``--trust-checkpoint``): only for files you trust."""
    import os

    from rote.utils.safe_pickle import load_checkpoint_file

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ckpt = load_checkpoint_file(path, map_location, trust=trust)
    if not isinstance(ckpt, dict):
        raise ValueError(f"{path} is not a rote checkpoint (it holds a {type(ckpt).__name__}, not a dict)")
    return _with_keys_added_since(ckpt)


def _with_keys_added_since(ckpt: dict) -> dict:
    """A PointRCNN checkpoint written before ``roi_head.size_anchor``,
    ``size_augment``, ``extent_bins``, ``refine_passes`` and
    ``augment.object_scaling`` existed gets the settings it was trained and
    evaluated with (sizes relative to the RoI, no RoI scaling, no extent
    histogram, one refinement pass, no object scaling)."""
    cfg = ckpt.get("config")
    if ckpt.get("format") == FORMAT and isinstance(cfg, dict):
        model, data = cfg.get("model", {}), cfg.get("data", {})
        if isinstance(model.get("roi_head"), dict):
            model["roi_head"].setdefault("size_anchor", "roi")
            model["roi_head"].setdefault("size_augment", [])
            model["roi_head"].setdefault("extent_bins", [])
            model["roi_head"].setdefault("refine_passes", 1)
        if isinstance(data.get("augment"), dict):
            data["augment"].setdefault("object_scaling", [1.0, 1.0])
    return ckpt


def checkpoint_of_format(ckpt, fmt: str, map_location="cpu", trust=False) -> dict:
    """`ckpt` (a dict or a file) when its ``format`` is `fmt`, else a ValueError
    naming the format it has (a PV-RCNN file given to PointRCNN, say)."""
    source = "the checkpoint" if isinstance(ckpt, dict) else str(ckpt)
    if not isinstance(ckpt, dict):
        ckpt = read_checkpoint(ckpt, map_location, trust)
    found = ckpt.get("format")
    if found != fmt:
        name = fmt.split(".", 1)[1].split("/", 1)[0]
        what = (
            f"a {found} checkpoint" if isinstance(found, str) and found.startswith("rote.") else "not a rote checkpoint"
        )
        raise ValueError(f"{source} is not a rote {name} checkpoint ({what}; rote.models.load_model reads any)")
    return ckpt


def load_checkpoint(path, map_location="cpu", trust=False) -> dict:
    """The dict of a PointRCNN checkpoint file (:func:`rote.models.load_checkpoint` takes any detector's)."""
    return checkpoint_of_format(path, FORMAT, map_location, trust)
