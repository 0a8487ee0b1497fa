"""Rote-DA's own steps (docs/method.md): the PP-score job over a dataset
(:mod:`rote.method.ppscore_job`, and the authors' file format in
:mod:`rote.method.authors_format`), pseudo-label refinement FB-F / PO-F
(:mod:`rote.method.refine`), FB-S targets (:mod:`rote.method.fbs`) and the
baselines it is compared with (:mod:`rote.method.baselines`)."""
