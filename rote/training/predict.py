"""Running a trained detector (PointRCNN or PV-RCNN) over a split and writing OpenPCDet's result
format (one dict per scan: ``frame_id``, ``name``, ``score``,
``boxes_lidar`` and the KITTI camera fields ``truncated``, ``occluded``,
``alpha``, ``bbox``, ``dimensions`` (l h w), ``location``, ``rotation_y``),
which ``rote eval`` and ``rote refine`` read.

:func:`predict_to_file` also writes the file; under ``torchrun`` it splits
the scans across the ranks in whole batches (each scan is predicted in the
batch, and with the point sample, it would have in one process) and rank 0
joins the ranks' files in scan order.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from rote.data import KittiDataset
from rote.geometry.boxes import box_corners
from rote.training.data import DetectionDataset, collate, to_device


def kitti_fields(boxes: np.ndarray, calib) -> dict:
    """The KITTI camera-frame fields of LiDAR boxes (image boxes clipped to
    the image, taken as twice the principal point)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    loc, hwl, ry = calib.boxes_lidar_to_camera(boxes)
    n = len(boxes)
    bbox = np.zeros((n, 4))
    if n:
        rect = calib.lidar_to_rect(box_corners(boxes).reshape(-1, 3))
        rect[:, 2] = np.maximum(rect[:, 2], 0.1)
        uv, _ = calib.rect_to_image(rect)
        uv = uv.reshape(n, 8, 2)
        w, h = 2 * calib.P2[0, 2], 2 * calib.P2[1, 2]
        bbox = np.column_stack(
            [
                uv[..., 0].min(1).clip(0, w - 1),
                uv[..., 1].min(1).clip(0, h - 1),
                uv[..., 0].max(1).clip(0, w - 1),
                uv[..., 1].max(1).clip(0, h - 1),
            ]
        )
    alpha = (ry - np.arctan2(loc[:, 0], loc[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    return {
        "truncated": np.zeros(n),
        "occluded": np.zeros(n),
        "alpha": alpha,
        "bbox": bbox,
        "dimensions": hwl[:, [2, 0, 1]],
        "location": loc,
        "rotation_y": ry,
    }


@torch.no_grad()
def predict(
    model: torch.nn.Module,
    dataset,
    *,
    split=None,
    frame_ids=None,
    batch_size=4,
    device=None,
    progress=True,
    stats: dict | None = None,
) -> list[dict]:
    """Detections of `model` (a :class:`rote.models.PointRCNN` or
    :class:`rote.models.PVRCNN`, e.g. from :func:`rote.models.load_model`)
    on every scan of the split (or `frame_ids`), in OpenPCDet's result layout.
    ``stats``, if given, receives the scans per second of the forward passes."""
    ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset, split)
    return _predict(model, ds, frame_ids, None, batch_size=batch_size, device=device, progress=progress, stats=stats)


@torch.no_grad()
def _predict(model, ds, frame_ids, positions, *, batch_size, device, progress, stats) -> list[dict]:
    """predict() on the scans at `positions` (a range) of the scan list, or
    on all of them: a scan's point sample depends on its position."""
    from tqdm import tqdm

    device = torch.device(device) if device is not None else next(model.parameters()).device
    model = model.to(device).eval()
    data = DetectionDataset(ds, model.config, train=False, frame_ids=frame_ids)
    loader = torch.utils.data.DataLoader(
        data, batch_size=batch_size, shuffle=False, collate_fn=collate, sampler=positions
    )
    classes = np.array(model.classes)
    results = []
    seconds = 0.0
    for batch in tqdm(loader, desc="predict", disable=not progress, unit="batch"):
        t0 = time.perf_counter()
        preds = model(to_device(batch, device))
        seconds += time.perf_counter() - t0
        for fid, p in zip(batch["frame_ids"], preds):
            boxes = p["boxes"].cpu().double().numpy()
            det = {
                "frame_id": fid,
                "name": classes[p["labels"].cpu().numpy() - 1] if len(boxes) else np.zeros(0, dtype=classes.dtype),
                "score": p["scores"].cpu().double().numpy(),
                "boxes_lidar": boxes,
            }
            det.update(kitti_fields(boxes, ds.calib(fid)))
            results.append(det)
    if stats is not None:
        stats["scans_per_s"] = len(results) / max(seconds, 1e-9)
        stats["seconds"] = seconds
    return results


def _part_path(path: Path, rank: int, world_size: int) -> Path:
    return path.parent / f".{path.name}.rank{rank:04d}-of-{world_size:04d}.pkl"


def predict_to_file(
    model,
    dataset,
    path,
    *,
    split=None,
    frame_ids=None,
    batch_size=4,
    device=None,
    progress=True,
    stats: dict | None = None,
) -> list[dict] | None:
    """:func:`predict` and :func:`rote.data.detections.save_detections` to `path` (.pkl
    or .npz). Under torchrun every rank predicts its share of whole batches
    (:func:`rote.training.distributed.batch_share`) into a part file beside
    `path`; rank 0 joins the parts in scan order into `path` and removes
    them. Returns the detections on rank 0 (in one process, always) and
    None on the other ranks, which return once `path` is written. ``stats``:
    scans per second of all ranks together (the slowest rank's forward time)."""
    from rote.data.detections import load_detections, save_detections
    from rote.training import distributed

    path = Path(path)
    ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset, split)
    world = distributed.current_world()
    if not world.distributed:
        dets = _predict(
            model, ds, frame_ids, None, batch_size=batch_size, device=device, progress=progress, stats=stats
        )
        save_detections(dets, path)
        return dets
    distributed.start(device if device is not None else next(model.parameters()).device)  # joins the group once
    ids = list(frame_ids) if frame_ids is not None else list(ds.frame_ids)
    share = distributed.batch_share(len(ids), batch_size, world)
    own = {}
    part = _predict(
        model, ds, ids, share, batch_size=batch_size, device=device, progress=progress and world.is_main, stats=own
    )
    save_detections(part, _part_path(path, world.rank, world.world_size))
    seconds = distributed.max_over_ranks(own["seconds"])  # also waits for every part file
    if stats is not None:
        stats["scans_per_s"] = len(ids) / max(seconds, 1e-9)
        stats["seconds"] = seconds
    dets = None
    if world.is_main:
        parts = [_part_path(path, r, world.world_size) for r in range(world.world_size)]
        dets = [d for p in parts for d in load_detections(p)]
        if [str(d["frame_id"]) for d in dets] != [str(f) for f in ids]:  # pragma: no cover - a broken share
            raise RuntimeError(f"{path}: the ranks' detections are not the scans in order")
        save_detections(dets, path)
        for p in parts:
            p.unlink()
    distributed.barrier()
    return dets
