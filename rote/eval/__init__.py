"""Detection evaluation: KITTI-metric AP (:mod:`rote.eval.kitti`), its
depth-range breakdown, nuScenes-style distance-matched AP
(:mod:`rote.eval.distance`) and readers for KITTI label directories and
OpenPCDet result files (:mod:`rote.eval.io`)."""

from . import distance, io, kitti

__all__ = ["distance", "io", "kitti"]
