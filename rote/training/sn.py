"""Statistical Normalization (Wang et al., CVPR 2020) as a training-time
transform: source cars (boxes and the points inside them) are resized to the
target domain's mean car size (:func:`rote.method.baselines.statistical_normalization`)."""

from __future__ import annotations

import numpy as np


def dataset_mean_size(root, split="train", cls="Car") -> np.ndarray:
    from rote.data import KittiDataset
    from rote.method.baselines import mean_box_size

    ds = KittiDataset(root, split)
    ds.check(("calib", "label_2"))
    pairs = [ds.boxes(f) for f in ds.frame_ids]
    return mean_box_size([b for b, _ in pairs], [n for _, n in pairs], cls)


def sn_transform(target_root, source_root, *, target_split="train", source_split="train"):
    """A ``transform(points, boxes, names, ppscore) -> (points, boxes)`` for
    :class:`rote.training.DetectionDataset` moving source cars to the target's
    mean car size (both means from the datasets' labels)."""
    from rote.method.baselines import statistical_normalization

    target = dataset_mean_size(target_root, target_split)
    source = dataset_mean_size(source_root, source_split)

    def transform(points, boxes, names, ppscore):
        if not len(boxes):
            return points, boxes
        return statistical_normalization(points, boxes, names, target, source)

    transform.sizes = (source, target)
    return transform
