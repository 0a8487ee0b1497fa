"""Foreground/Background Supervision (FB-S, docs/method.md §4): PP-scores change
the per-point classification targets of a point-classifying first stage
(PointRCNN), trained with the sigmoid focal loss
(:func:`rote.models.losses.sigmoid_focal_loss`).

>>> targets, weights = fbs_targets(point_labels, ppscore, num_classes=3)
>>> loss = sigmoid_focal_loss(logits, torch.from_numpy(targets), torch.from_numpy(weights))

`point_labels` (N,) int: -1 ignore (e.g. PointRCNN's margin around boxes),
0 background, k in 1..C class k (from the pseudo-labels). Two presets:

* ``"paper"`` (default) -- the paper's rule: the target is all zeros where
  tau > tau_U, all ones where tau < tau_L and the pseudo-label says
  background, the one-hot pseudo-label otherwise. Every non-ignored point
  has weight 1 / max(1, P), P = the points with a foreground target (the
  usual PointRCNN normaliser, counted after the change).
* ``"authors"`` (old name ``"reference"``) -- the authors' code: points with tau_L <= tau < tau_U
  are left out of the loss (weight 0, whatever their label); non-ignored
  points with tau >= tau_U get background; the all-ones points (tau < tau_L,
  background pseudo-label) have their loss weighted by 0.1; the normaliser
  P counts the non-ignored points with tau < tau_L (whatever their label).

Ignored points (-1) keep weight 0 in both presets. Box regression targets
are not changed (not handled here).
"""

from __future__ import annotations

import numpy as np

from rote.utils.deprecation import renamed_value, warn_renamed_attribute

__all__ = ["fbs_targets", "FBS_PRESETS", "OLD_FBS_PRESETS", "AUTHORS_ONES_WEIGHT"]

FBS_PRESETS = ("paper", "authors")
OLD_FBS_PRESETS = {"reference": "authors"}  # deprecated names
AUTHORS_ONES_WEIGHT = 0.1  # the authors' MARGIN_WEIGHT
_OLD_NAMES = {"PRESETS": "FBS_PRESETS", "REFERENCE_ONES_WEIGHT": "AUTHORS_ONES_WEIGHT"}


def __getattr__(name):
    if name in _OLD_NAMES:
        warn_renamed_attribute(__name__, name, _OLD_NAMES[name])
        return globals()[_OLD_NAMES[name]]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _unit(value, name) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [0, 1], got {value!r}") from None
    if not (0.0 <= v <= 1.0):
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")
    return v


def fbs_targets(point_labels, ppscore, num_classes, *, tau_l=0.2, tau_u=0.8, preset="paper"):
    """Per-point classification targets and loss weights for FB-S.

    Returns ``(targets, weights)``: float32 (N, C) and float32 (N,), ready for
    :func:`sigmoid_focal_loss` (whose sum is then the normalised loss).
    """
    if isinstance(num_classes, bool) or not isinstance(num_classes, (int, np.integer)) or num_classes < 1:
        raise ValueError(f"num_classes must be a positive integer, got {num_classes!r}")
    preset = renamed_value(preset, OLD_FBS_PRESETS, "FB-S preset")
    if preset not in FBS_PRESETS:
        raise ValueError(f"preset must be 'paper' or 'authors', got {preset!r}")
    lo, hi = _unit(tau_l, "tau_l"), _unit(tau_u, "tau_u")
    if lo > hi:
        raise ValueError(f"tau_l must not exceed tau_u, got tau_l={tau_l!r}, tau_u={tau_u!r}")
    labels = np.asarray(point_labels)
    if labels.ndim != 1:
        raise ValueError(f"point_labels must be 1-D (one label per point), got shape {labels.shape}")
    if labels.size and not np.issubdtype(labels.dtype, np.integer):
        if (
            np.issubdtype(labels.dtype, np.floating)
            and np.all(np.isfinite(labels))
            and np.all(labels == np.round(labels))
        ):
            labels = labels.astype(np.int64)
        else:
            raise ValueError(f"point_labels must be integers (-1 ignore, 0 background, k class k), got {labels.dtype}")
    labels = labels.astype(np.int64, copy=False)
    bad = (labels < -1) | (labels > num_classes)
    if bad.any():
        raise ValueError(
            f"point_labels must be in -1..{num_classes}, got {int(labels[bad][0])} at point "
            f"{int(np.flatnonzero(bad)[0])}"
        )
    tau = np.asarray(ppscore)
    if tau.dtype == object or not (np.issubdtype(tau.dtype, np.floating) or np.issubdtype(tau.dtype, np.integer)):
        raise ValueError(f"ppscore must hold real numbers, got dtype {tau.dtype}")
    if tau.shape != labels.shape:
        raise ValueError(f"ppscore must have shape {labels.shape}, one per point, got {tau.shape}")
    tau = tau.astype(np.float64)
    if not np.isfinite(tau).all():
        raise ValueError(
            f"ppscore has {int((~np.isfinite(tau)).sum())} non-finite value(s) (NaN or inf), first at "
            f"point {int(np.flatnonzero(~np.isfinite(tau))[0])}"
        )
    if tau.size and (tau.min() < 0 or tau.max() > 1):
        raise ValueError(f"ppscore must be in [0, 1], got values in [{tau.min():g}, {tau.max():g}]")

    n = len(labels)
    valid = labels >= 0
    targets = np.zeros((n, num_classes), np.float32)
    fg = labels > 0
    targets[np.flatnonzero(fg), labels[fg] - 1] = 1.0
    weights = valid.astype(np.float64)
    if preset == "paper":
        background = valid & (tau > hi)
        ones = valid & (tau < lo) & (labels == 0)
        targets[background] = 0.0
        targets[ones] = 1.0
        normaliser = max(1, int((valid & (targets.max(axis=1, initial=0) > 0)).sum()))
    else:
        band = (tau >= lo) & (tau < hi)
        background = valid & (tau >= hi)
        ones = valid & (tau < lo) & (labels == 0)
        targets[background] = 0.0
        targets[ones] = 1.0
        weights[band] = 0.0
        weights[ones] *= AUTHORS_ONES_WEIGHT
        normaliser = max(1, int((valid & (tau < lo)).sum()))
    return targets, (weights / normaliser).astype(np.float32)
