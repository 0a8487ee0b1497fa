"""rote: unsupervised adaptation of LiDAR 3D object detectors from repeated traversals (Rote-DA).

The C++ core (``rote._core``) does the geometry; this package wraps it.
"""

from rote.geometry.neighbors import KDTree, RadiusGrid
from rote.geometry.ppscore import TraversalIndex, aggregate_traversal, compute_ppscore, entropy_score

__version__ = "0.1.0"

__all__ = [
    "KDTree",
    "RadiusGrid",
    "TraversalIndex",
    "aggregate_traversal",
    "compute_ppscore",
    "entropy_score",
]
