"""Geometry on the C++ core: neighbour search (:mod:`rote.geometry.neighbors`),
PP-scores (:mod:`rote.geometry.ppscore`), 3D boxes (:mod:`rote.geometry.boxes`),
point-cloud ops used by the detectors (:mod:`rote.geometry.ops`) and sparse
voxel convolution (:mod:`rote.geometry.sparse`). Depends only on
:mod:`rote.utils` and ``rote._core``."""
