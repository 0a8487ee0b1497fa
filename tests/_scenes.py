"""Tiny synthetic detection scenes shared by the detector tests."""

import math

import torch


def toy_scene(boxes, clutter_size, clutter_origin, batch=2, n=512, seed=0):
    """Ground clutter in the box clutter_origin + [0, clutter_size) plus the
    points of each box (x, y, z, dx, dy, dz, heading, class) -- a batch of
    (B, n, 3) points with the same gt_boxes (B, K, 8) in every scan."""
    g = torch.Generator().manual_seed(seed)
    boxes = torch.tensor(boxes, dtype=torch.float32)
    pts = []
    for _ in range(batch):
        clutter = torch.rand(n // 2, 3, generator=g) * torch.tensor(clutter_size) + torch.tensor(clutter_origin)
        objs = []
        for box in boxes:
            local = (torch.rand(n // 6, 3, generator=g) - 0.5) * box[3:6] * 0.95
            c, s = math.cos(box[6]), math.sin(box[6])
            xy = torch.stack([local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c], 1)
            objs.append(torch.cat([xy + box[:2], local[:, 2:] + box[2]], 1))
        pts.append(torch.cat([clutter] + objs)[:n])
    return {"points": torch.stack(pts), "gt_boxes": boxes[None].repeat(batch, 1, 1)}
