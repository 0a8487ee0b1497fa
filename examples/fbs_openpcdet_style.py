"""FB-S in an OpenPCDet-style point head loss, runnable on rote's own point head.

OpenPCDet's PointRCNN point head (``PointHeadBox``) keeps, for the batch,

* ``point_cls_labels`` (N,) int: -1 ignore, 0 background, k for class k
  (from the boxes: ``assign_stack_targets``), and
* ``point_cls_preds`` (N, C) logits,

and its ``get_cls_layer_loss`` turns them into the sigmoid focal loss. FB-S
(docs/method.md §4) only changes that loss: :func:`fbs_cls_loss` below is the
drop-in replacement, given the PP-score of each point. rote's point head
(:class:`rote.models.point_head.PointHead`) exposes the same two tensors, so
this script runs the replacement on a real scene:

1. simulates a tiny repeated-traversal world (or takes ``--dataset DIR``
   with ``ppscore/`` and ``label_2/``) and computes its PP-scores;
2. builds PointRCNN's first stage (``small`` config), assigns the point
   labels from the boxes, and fine-tunes a few steps with the FB-S loss;
3. prints how many point targets FB-S changed and the loss per step.

    python examples/fbs_openpcdet_style.py [--dataset DIR] [--steps 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import torch

from rote.method.fbs import fbs_targets
from rote.models.losses import sigmoid_focal_loss


def fbs_cls_loss(
    point_cls_labels: torch.Tensor,
    point_cls_preds: torch.Tensor,
    ppscore: torch.Tensor,
    *,
    tau_l=0.2,
    tau_u=0.8,
    preset="paper",
    alpha=0.25,
    gamma=2.0,
) -> torch.Tensor:
    """What goes into OpenPCDet's ``PointHeadTemplate.get_cls_layer_loss``
    in place of its one-hot targets and weights: (N,) labels, (N, C) logits,
    (N,) PP-scores of the same points -> the normalised focal loss."""
    num_classes = point_cls_preds.shape[-1]
    targets, weights = fbs_targets(
        point_cls_labels.detach().cpu().numpy(),
        ppscore.detach().cpu().numpy(),
        num_classes,
        tau_l=tau_l,
        tau_u=tau_u,
        preset=preset,
    )
    targets = torch.from_numpy(targets).to(point_cls_preds.device)
    weights = torch.from_numpy(weights).to(point_cls_preds.device)
    return sigmoid_focal_loss(point_cls_preds, targets, weights, alpha, gamma)


def tiny_world(root: Path) -> Path:
    from rote.method.ppscore_job import run_ppscore_job
    from rote.sim import get_preset, simulate

    p = get_preset("lyft-like")
    p = get_preset(p, route_length=100.0, traversals=3, lidar=dataclasses.replace(p.lidar, azimuth_steps=600))
    simulate(root, p, seed=0, workers=1, progress=False)
    run_ppscore_job(root, mode="map", progress=False, report=False)
    return root


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", help="KITTI-layout dataset with ppscore/ (default: simulate a tiny one)")
    ap.add_argument("--steps", type=int, default=20)
    args = ap.parse_args()

    from rote.models import PointRCNN
    from rote.training import DetectionDataset, collate

    tmp = None
    if args.dataset:
        root = Path(args.dataset)
    else:
        tmp = tempfile.TemporaryDirectory()
        print("simulating a tiny world and its PP-scores ...")
        root = tiny_world(Path(tmp.name) / "world")
    torch.manual_seed(0)
    model = PointRCNN("small")
    from rote.data import KittiDataset

    ds = KittiDataset(root, "train")
    scored = [f for f in ds.frame_ids if ds.path("ppscore", f).is_file()]  # the PP-score job drops a few
    data = DetectionDataset(ds, model.config, train=True, use_ppscore=True, frame_ids=scored[:2])
    batch = collate([data[i] for i in range(len(data))])
    opt = torch.optim.Adam(list(model.backbone.parameters()) + list(model.point_head.parameters()), lr=1.5e-3)
    model.train()
    xyz = batch["points"][..., :3]
    for step in range(args.steps):
        cls_preds, box_preds = model.point_head(model.backbone(xyz, None))
        labels, box_targets = model.point_head.assign_targets(xyz, batch["gt_boxes"])
        # OpenPCDet's layout: one row per point of the batch.
        point_cls_labels = labels.reshape(-1)
        point_cls_preds = cls_preds.reshape(-1, cls_preds.shape[-1])
        ppscore = batch["ppscore"].reshape(-1)
        loss = fbs_cls_loss(point_cls_labels, point_cls_preds, ppscore)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step == 0:
            t, w = fbs_targets(point_cls_labels.numpy(), ppscore.numpy(), cls_preds.shape[-1])
            plain = np.eye(cls_preds.shape[-1] + 1)[np.maximum(point_cls_labels.numpy(), 0)][:, 1:]
            changed = (np.abs(t - plain).sum(1) > 0) & (point_cls_labels.numpy() >= 0)
            print(
                f"{len(ppscore)} points: {int((point_cls_labels > 0).sum())} foreground by the boxes, "
                f"FB-S changed the targets of {int(changed.sum())} "
                f"({int((t.sum(1) == 0)[point_cls_labels.numpy() > 0].sum())} foreground -> background, "
                f"{int((t.min(1) == 1)[point_cls_labels.numpy() == 0].sum())} background -> all classes)"
            )
        print(f"step {step + 1:3d}: FB-S point classification loss {float(loss.detach()):.4f}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
