"""Datasets in the KITTI object layout (plus rote's traversal metadata).

See :mod:`rote.data.kitti` for the file formats and
:class:`rote.data.KittiDataset` for reading a dataset.
"""

from rote.data.dataset import Frame, KittiDataset
from rote.data.kitti import (
    OBJECT_POINT_CLASSES,
    POINT_CLASS_IDS,
    POINT_CLASSES,
    Calibration,
    Labels,
    PointClass,
    format_labels,
    read_calib,
    read_labels,
    read_point_labels,
    read_pose,
    read_ppscore,
    read_velodyne,
    write_calib,
    write_labels,
    write_point_labels,
    write_pose,
    write_velodyne,
)
from rote.data.traversals import Traversal, TraversalSet, read_traversals, write_traversals

__all__ = [
    "OBJECT_POINT_CLASSES",
    "POINT_CLASSES",
    "POINT_CLASS_IDS",
    "PointClass",
    "Calibration",
    "Frame",
    "KittiDataset",
    "Labels",
    "Traversal",
    "TraversalSet",
    "format_labels",
    "read_calib",
    "read_labels",
    "read_point_labels",
    "read_pose",
    "read_ppscore",
    "read_traversals",
    "read_velodyne",
    "write_calib",
    "write_labels",
    "write_point_labels",
    "write_pose",
    "write_traversals",
    "write_velodyne",
]
