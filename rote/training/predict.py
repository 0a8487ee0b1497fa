"""Running a trained detector (PointRCNN or PV-RCNN) over a split and writing OpenPCDet's result
format (one dict per scan: ``frame_id``, ``name``, ``score``,
``boxes_lidar`` and the KITTI camera fields ``truncated``, ``occluded``,
``alpha``, ``bbox``, ``dimensions`` (l h w), ``location``, ``rotation_y``),
which ``rote eval`` and ``rote refine`` read."""

from __future__ import annotations

import time

import numpy as np
import torch

from ..data import KittiDataset
from .data import DetectionDataset, collate, to_device


def _corners(boxes: np.ndarray) -> np.ndarray:
    signs = np.array([[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                      [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]]) / 2
    local = signs[None] * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, 0:3]


def kitti_fields(boxes: np.ndarray, calib) -> dict:
    """The KITTI camera-frame fields of LiDAR boxes (image boxes clipped to
    the image, taken as twice the principal point)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    loc, hwl, ry = calib.boxes_lidar_to_camera(boxes)
    n = len(boxes)
    bbox = np.zeros((n, 4))
    if n:
        rect = calib.lidar_to_rect(_corners(boxes).reshape(-1, 3))
        rect[:, 2] = np.maximum(rect[:, 2], 0.1)
        uv, _ = calib.rect_to_image(rect)
        uv = uv.reshape(n, 8, 2)
        w, h = 2 * calib.P2[0, 2], 2 * calib.P2[1, 2]
        bbox = np.column_stack([uv[..., 0].min(1).clip(0, w - 1), uv[..., 1].min(1).clip(0, h - 1),
                                uv[..., 0].max(1).clip(0, w - 1), uv[..., 1].max(1).clip(0, h - 1)])
    alpha = (ry - np.arctan2(loc[:, 0], loc[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    return {"truncated": np.zeros(n), "occluded": np.zeros(n), "alpha": alpha, "bbox": bbox,
            "dimensions": hwl[:, [2, 0, 1]], "location": loc, "rotation_y": ry}


@torch.no_grad()
def predict(model: torch.nn.Module, dataset, *, split=None, frame_ids=None, batch_size=4, device=None, progress=True,
            stats: dict | None = None) -> list[dict]:
    """Detections of `model` (a :class:`rote.models.PointRCNN` or
    :class:`rote.models.PVRCNN`, e.g. from :func:`rote.models.load_model`)
    on every scan of the split (or `frame_ids`), in OpenPCDet's result layout.
    ``stats``, if given, receives the scans per second of the forward passes."""
    from tqdm import tqdm

    ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset, split)
    device = torch.device(device) if device is not None else next(model.parameters()).device
    model = model.to(device).eval()
    data = DetectionDataset(ds, model.config, train=False, frame_ids=frame_ids)
    loader = torch.utils.data.DataLoader(data, batch_size=batch_size, shuffle=False, collate_fn=collate)
    classes = np.array(model.classes)
    results = []
    seconds = 0.0
    for batch in tqdm(loader, desc="predict", disable=not progress, unit="batch"):
        t0 = time.perf_counter()
        preds = model(to_device(batch, device))
        seconds += time.perf_counter() - t0
        for fid, p in zip(batch["frame_ids"], preds):
            boxes = p["boxes"].cpu().double().numpy()
            det = {"frame_id": fid, "name": classes[p["labels"].cpu().numpy() - 1] if len(boxes)
                   else np.zeros(0, dtype=classes.dtype),
                   "score": p["scores"].cpu().double().numpy(), "boxes_lidar": boxes}
            det.update(kitti_fields(boxes, ds.calib(fid)))
            results.append(det)
    if stats is not None:
        stats["scans_per_s"] = len(data) / max(seconds, 1e-9)
        stats["seconds"] = seconds
    return results
