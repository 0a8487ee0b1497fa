"""Losses shared by the detectors."""

from __future__ import annotations

import math

__all__ = ["sigmoid_focal_loss"]


def sigmoid_focal_loss(logits, targets, weights, alpha=0.25, gamma=2.0, *, reduction="sum"):
    """Sigmoid focal loss (Lin et al. 2017) in torch, as OpenPCDet computes it:
    ``w_i * alpha_t * (1 - p_t)^gamma * BCE(x, y)`` per point i and class c,
    with ``p = sigmoid(x)``, ``p_t = y p + (1 - y)(1 - p)`` and ``alpha_t =
    y alpha + (1 - y)(1 - alpha)``; the BCE is computed from the logits in
    a stable form. `logits`, `targets`: (N, C); `weights`: (N,) (or (N, C)).
    `reduction`: ``"sum"`` (default; with :func:`fbs_targets`' weights, the
    normalised loss), ``"mean"`` or ``"none"`` (the (N, C) terms).

    torch is imported here, so ``import rote`` stays light.
    """
    import torch

    if not isinstance(logits, torch.Tensor):
        raise ValueError(f"logits must be a torch.Tensor, got {type(logits).__name__}")
    if not logits.is_floating_point():
        raise ValueError(f"logits must be a floating-point tensor, got {logits.dtype}")
    targets = torch.as_tensor(targets, dtype=logits.dtype, device=logits.device)
    weights = torch.as_tensor(weights, dtype=logits.dtype, device=logits.device)
    if logits.dim() != 2:
        raise ValueError(f"logits must be (N, C), got shape {tuple(logits.shape)}")
    if targets.shape != logits.shape:
        raise ValueError(f"targets must have the shape of logits {tuple(logits.shape)}, got {tuple(targets.shape)}")
    if weights.shape == logits.shape[:1]:
        weights = weights.unsqueeze(-1)
    elif weights.shape != logits.shape:
        raise ValueError(f"weights must be (N,) or (N, C) for logits {tuple(logits.shape)}, got {tuple(weights.shape)}")
    try:
        a, g = float(alpha), float(gamma)
    except (TypeError, ValueError):
        raise ValueError("alpha and gamma must be numbers") from None
    if not (0.0 <= a <= 1.0) or not (math.isfinite(g) and g >= 0):
        raise ValueError(f"alpha must be in [0, 1] and gamma >= 0, got alpha={alpha!r}, gamma={gamma!r}")
    if reduction not in ("sum", "mean", "none"):
        raise ValueError(f"reduction must be 'sum', 'mean' or 'none', got {reduction!r}")
    p = torch.sigmoid(logits)
    alpha_t = targets * a + (1 - targets) * (1 - a)
    pt = targets * (1 - p) + (1 - targets) * p  # 1 - p_t
    bce = torch.clamp(logits, min=0) - logits * targets + torch.log1p(torch.exp(-torch.abs(logits)))
    loss = alpha_t * pt.pow(g) * bce * weights
    if reduction == "sum":
        return loss.sum()
    if reduction == "mean":
        return loss.mean()
    return loss
