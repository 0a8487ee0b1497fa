"""Detection evaluation: KITTI-metric AP (:mod:`rote.eval.kitti`), its
depth-range breakdown, nuScenes-style distance-matched AP
(:mod:`rote.eval.distance`), bootstrap intervals (:mod:`rote.eval.bootstrap`),
readers for KITTI label directories and OpenPCDet result files
(:mod:`rote.eval.annotations`) and the AUROC of PP-scores
(:mod:`rote.eval.auroc`)."""

from rote.eval import annotations, distance, kitti

__all__ = ["annotations", "distance", "kitti"]


def __getattr__(name):
    if name == "io":  # the old name of `annotations`, kept for one release
        import importlib

        return importlib.import_module("rote.eval.io")
    raise AttributeError(f"module 'rote.eval' has no attribute {name!r}")
