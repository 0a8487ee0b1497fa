"""Box coding in torch: the point-based residual coder of PointRCNN's first
stage, the RoI residual coder of its second stage, and box helpers.

Boxes are LiDAR boxes ``(x, y, z, dx, dy, dz, heading)``, z the centre.
"""

from __future__ import annotations

import math

import torch


def limit_period(angle: torch.Tensor, offset: float = 0.5, period: float = 2 * math.pi) -> torch.Tensor:
    """Wrap angles into [-offset * period, (1 - offset) * period)."""
    return angle - torch.floor(angle / period + offset) * period


def rotate_z(points: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rotate (..., N, 3+) points about z by angle (...,), one angle per set of N (counter-clockwise)."""
    c, s = torch.cos(angle)[..., None], torch.sin(angle)[..., None]
    x, y = points[..., 0], points[..., 1]
    out = points.clone()
    out[..., 0] = x * c - y * s
    out[..., 1] = x * s + y * c
    return out


def box_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 7) boxes -> (..., 8, 3) corners."""
    signs = (
        boxes.new_tensor(
            [[1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1], [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]]
        )
        / 2
    )
    local = signs * boxes[..., None, 3:6]
    return rotate_z(local, boxes[..., 6]) + boxes[..., None, 0:3]


HEADING_CODES = ("direction", "axis")


class PointResidualCoder:
    """Boxes relative to a point and a class mean size (OpenPCDet's
    PointResidualCoder with mean sizes): centre offsets over the anchor's
    diagonal (z over its height), log size ratios, and the heading as cos
    and sin. 8 numbers per box.

    ``heading_code="direction"`` codes (cos t, sin t), as OpenPCDet does;
    ``"axis"`` codes (cos 2t, sin 2t), the box's axis without its front: a
    point that cannot tell a car's front from its back (one side seen, a
    symmetric shape) then has one right answer instead of two opposite ones
    whose average is no heading at all. Box overlap, and so AP, does not
    depend on the front; decoded headings lie in [-pi/2, pi/2)."""

    code_size = 8

    def __init__(self, mean_sizes, heading_code: str = "direction"):
        self.mean_sizes = torch.as_tensor(mean_sizes, dtype=torch.float32)
        if self.mean_sizes.ndim != 2 or self.mean_sizes.shape[1] != 3 or (self.mean_sizes <= 0).any():
            raise ValueError(f"mean_sizes must be one positive (dx, dy, dz) per class, got {mean_sizes}")
        if heading_code not in HEADING_CODES:
            raise ValueError(f"heading_code must be one of {', '.join(HEADING_CODES)}, got {heading_code!r}")
        self.heading_factor = 2.0 if heading_code == "axis" else 1.0

    def _anchor(self, labels, like):
        return self.mean_sizes.to(like.device, like.dtype)[labels]

    def encode(self, boxes, points, labels):
        """boxes (N, 7), points (N, 3), labels (N,) 0-based classes -> (N, 8)."""
        a = self._anchor(labels, boxes)
        diag = torch.sqrt(a[:, 0] ** 2 + a[:, 1] ** 2)
        d = boxes[:, 0:3] - points[:, 0:3]
        return torch.stack(
            [
                d[:, 0] / diag,
                d[:, 1] / diag,
                d[:, 2] / a[:, 2],
                torch.log(boxes[:, 3] / a[:, 0]),
                torch.log(boxes[:, 4] / a[:, 1]),
                torch.log(boxes[:, 5] / a[:, 2]),
                torch.cos(self.heading_factor * boxes[:, 6]),
                torch.sin(self.heading_factor * boxes[:, 6]),
            ],
            dim=1,
        )

    def decode(self, codes, points, labels):
        a = self._anchor(labels, codes)
        diag = torch.sqrt(a[:, 0] ** 2 + a[:, 1] ** 2)
        xyz = points[:, 0:3] + torch.stack([codes[:, 0] * diag, codes[:, 1] * diag, codes[:, 2] * a[:, 2]], dim=1)
        size = torch.exp(codes[:, 3:6].clamp(max=6.0)) * a
        heading = torch.atan2(codes[:, 7], codes[:, 6]) / self.heading_factor
        if self.heading_factor != 1.0:
            heading = limit_period(heading, 0.5, math.pi)  # atan2's +pi/2 end folds to -pi/2
        return torch.cat([xyz, size, heading[:, None]], dim=1)


class RoIResidualCoder:
    """Boxes relative to a RoI in the RoI's canonical frame (its centre at the
    origin, its heading along +x): offsets over the RoI's diagonal (z over its
    height), log size ratios (to the RoI's size or to given anchor sizes),
    heading residual. 7 numbers per box."""

    code_size = 7

    @staticmethod
    def encode(boxes_canonical, rois, size_anchors=None):
        """`size_anchors` (N, 3): the sizes the log ratios are taken against
        (default the RoIs' own sizes)."""
        diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2)
        anchor = rois[:, 3:6] if size_anchors is None else size_anchors
        return torch.cat(
            [
                boxes_canonical[:, 0:1] / diag[:, None],
                boxes_canonical[:, 1:2] / diag[:, None],
                boxes_canonical[:, 2:3] / rois[:, 5:6],
                torch.log(boxes_canonical[:, 3:6] / anchor),
                boxes_canonical[:, 6:7],
            ],
            dim=1,
        )

    @staticmethod
    def decode(codes, rois, size_anchors=None):
        """Codes (N, 7) of RoIs (N, 7) -> boxes in the LiDAR frame."""
        diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2)
        local = torch.stack([codes[:, 0] * diag, codes[:, 1] * diag, codes[:, 2] * rois[:, 5]], dim=1)
        centre = rotate_z(local[:, None], rois[:, 6])[:, 0] + rois[:, 0:3]
        anchor = rois[:, 3:6] if size_anchors is None else size_anchors
        size = torch.exp(codes[:, 3:6].clamp(max=6.0)) * anchor
        heading = limit_period(codes[:, 6] + rois[:, 6])
        return torch.cat([centre, size, heading[:, None]], dim=1)


def to_canonical(boxes, rois):
    """Boxes (N, 7) expressed in the canonical frame of RoIs (N, 7)."""
    centre = rotate_z((boxes[:, 0:3] - rois[:, 0:3])[:, None], -rois[:, 6])[:, 0]
    heading = limit_period(boxes[:, 6] - rois[:, 6])
    return torch.cat([centre, boxes[:, 3:6], heading[:, None]], dim=1)
