"""Pseudo-label refinement (docs/method.md §3): Foreground/Background Filtering
(FB-F) with PP-scores and Posterior Filtering (PO-F) with class caps.

>>> from rote.data.detections import load_detections
>>> from rote.method.refine import refine
>>> pseudo = refine(load_detections("result.pkl"), "data/lyft")   # FB-F + PO-F
>>> print(pseudo.report.table())

* :func:`fb_filter` -- FB-F for one scan: a box is kept iff it contains at
  least one point and the `percentile`-th percentile (linear interpolation,
  numpy's default) of its points' PP-scores is <= `threshold`.
* :func:`class_caps` -- k_c = beta * N_c^S / N_scenes^S * N_scenes^T.
* :func:`po_filter` -- the top k_c boxes of each class over the whole set.
* :func:`refine` -- both over a dataset, on a process pool or a Ray cluster,
  with a report of what each step kept and, where the dataset has labels,
  the precision and recall of the pseudo-labels before and after; its
  settings as keyword arguments or a :class:`RefineOptions`.

The modules: :mod:`.fbf` (FB-F), :mod:`.pof` (PO-F and the caps),
:mod:`.report` (the report, the pseudo-labels, the matching against ground
truth) and :mod:`.job` (:func:`refine` over a dataset).
"""

# MISSING, OVERLAPS and source_statistics are offered here as before, outside __all__.
from rote.method.refine.fbf import ASSIGNMENTS, fb_filter, fb_percentiles
from rote.method.refine.job import MISSING as MISSING
from rote.method.refine.job import ORDERS, RefineOptions, refine
from rote.method.refine.pof import (
    CAP_RULES,
    KITTI_COUNTS,
    KITTI_SCENES,
    class_caps,
    po_filter,
    po_masks,
)
from rote.method.refine.pof import source_statistics as source_statistics
from rote.method.refine.report import OVERLAPS as OVERLAPS
from rote.method.refine.report import PseudoLabels, RefineReport

__all__ = [
    "KITTI_COUNTS",
    "KITTI_SCENES",
    "ASSIGNMENTS",
    "ORDERS",
    "CAP_RULES",
    "fb_percentiles",
    "fb_filter",
    "class_caps",
    "po_masks",
    "po_filter",
    "refine",
    "PseudoLabels",
    "RefineReport",
    "RefineOptions",
]
