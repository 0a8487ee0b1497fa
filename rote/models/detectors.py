"""The detectors rote trains, by name: ``"pointrcnn"`` (:class:`PointRCNN`,
:func:`load_config`) and ``"pvrcnn"`` (:class:`PVRCNN`,
:func:`load_pvrcnn_config`). Each :class:`Detector` also knows its checkpoint
format, the losses the trainer logs and whether FB-S applies to it.

:func:`load_checkpoint` reads any rote checkpoint and :func:`load_model`
builds the model its format names; :func:`detector_of_config` tells the two
configs apart by their model section.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from rote.models import pointrcnn, pvrcnn
from rote.models.config import load_config, read_merged, read_yaml


@dataclass(frozen=True)
class Detector:
    name: str
    model_class: type
    load_config: Callable[..., dict]
    checkpoint_format: str
    loss_keys: tuple  # what the trainer logs and plots; "loss" is their sum
    has_fbs: bool  # a point-classification stage whose targets FB-S can soften (docs/method.md §4)
    config_marker: str  # a key of the config's model section that only this detector has

    def label(self) -> str:
        return self.model_class.__name__


POINTRCNN_LOSS_KEYS = ("loss", "point_cls", "point_box", "rcnn_cls", "rcnn_box", "rcnn_corner")

DETECTORS = {
    d.name: d
    for d in (
        Detector(
            "pointrcnn",
            pointrcnn.PointRCNN,
            load_config,
            pointrcnn.FORMAT,
            POINTRCNN_LOSS_KEYS,
            has_fbs=True,
            config_marker="mean_sizes",
        ),
        Detector(
            "pvrcnn",
            pvrcnn.PVRCNN,
            pvrcnn.load_pvrcnn_config,
            pvrcnn.FORMAT,
            pvrcnn.LOSS_KEYS,
            has_fbs=False,
            config_marker="voxel",
        ),
    )
}
DEFAULT = "pointrcnn"  # what a bare config name ("small", "paper") means without a detector


def get_detector(name) -> Detector:
    """The detector called `name` (``pointrcnn`` or ``pvrcnn``)."""
    if isinstance(name, Detector):
        return name
    if name not in DETECTORS:
        raise ValueError(f"unknown detector {name!r}: choose from {', '.join(DETECTORS)}")
    return DETECTORS[name]


def detector_of_checkpoint(ckpt: dict, source="the checkpoint") -> Detector:
    """The detector whose format a checkpoint dict has."""
    found = ckpt.get("format") if isinstance(ckpt, dict) else None
    for det in DETECTORS.values():
        if det.checkpoint_format == found:
            return det
    wanted = " or a ".join(f"rote {d.label()} checkpoint" for d in DETECTORS.values())
    known = ", ".join(d.checkpoint_format for d in DETECTORS.values())
    raise ValueError(f"{source} is not a {wanted} (format {found!r}; known: {known})")


def detector_of_config(config) -> Detector | None:
    """The detector a config dict or YAML file is for, by its model section
    (a file's merged over its bases, or its own where a base is a detector's
    short name such as ``small``); None for a built-in name (``small``,
    ``paper``: both detectors have one) or a config that fits neither (its
    loader then names the problem)."""
    if isinstance(config, dict):
        data = config
    else:
        name = os.fspath(config)
        if not (name.endswith((".yaml", ".yml")) or os.path.sep in name or os.path.isfile(name)):
            return None
        try:
            data = read_merged(Path(name))
        except (ValueError, OSError):  # a base this cannot resolve: the loader will, or will name the problem
            data = read_yaml(Path(name))
    model = data.get("model")
    if not isinstance(model, dict):
        return None
    matches = [d for d in DETECTORS.values() if d.config_marker in model]
    return matches[0] if len(matches) == 1 else None


def resolve_detector(detector=None, *, config=None, ckpt: dict | None = None) -> Detector:
    """The detector to use: `detector` if given (checked against the config
    and the checkpoint), else the checkpoint's, else the config's, else
    PointRCNN. A mismatch is a ValueError naming both."""
    from_ckpt = detector_of_checkpoint(ckpt) if ckpt is not None else None
    from_config = detector_of_config(config) if config is not None else None
    chosen = get_detector(detector) if detector is not None else from_ckpt or from_config or DETECTORS[DEFAULT]
    for other, what in ((from_ckpt, "checkpoint"), (from_config, "config")):
        if other is not None and other is not chosen:
            raise ValueError(f"the {what} is for {other.name}, not {chosen.name}")
    return chosen


def load_checkpoint(path, map_location="cpu", trust=False) -> dict:
    """The dict of any rote detector's checkpoint file (``format`` says which),
    read without running code from it unless `trust` (:func:`rote.models.pointrcnn.read_checkpoint`)."""
    ckpt = pointrcnn.read_checkpoint(path, map_location, trust)
    detector_of_checkpoint(ckpt, source=os.fspath(path))
    return ckpt


def load_model(ckpt, map_location="cpu", trust=False):
    """The model (PointRCNN or PV-RCNN) of a checkpoint dict or file (`trust`: see :func:`load_checkpoint`).
    A checkpoint whose config, weight names, shapes or dtypes do not fit, or
    whose weights hold NaN or inf, is a ValueError naming it."""
    source = "the checkpoint" if isinstance(ckpt, dict) else os.fspath(ckpt)
    if not isinstance(ckpt, dict):
        ckpt = load_checkpoint(ckpt, map_location, trust)
    det = detector_of_checkpoint(ckpt, source)
    if not isinstance(ckpt.get("config"), dict) or not isinstance(ckpt.get("model"), dict):
        raise ValueError(f"{source}: a rote checkpoint holds a 'config' dict and a 'model' dict of weights")
    try:
        model = det.model_class(ckpt["config"])
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    except (TypeError, RuntimeError, MemoryError) as exc:  # a config whose sizes torch cannot build
        raise ValueError(f"{source}: its config does not build a model ({type(exc).__name__}: {exc})") from None
    _check_weights(ckpt["model"], model.state_dict(), source)
    model.load_state_dict(ckpt["model"])
    return model


def _check_weights(weights: dict, expected: dict, source: str) -> None:
    """The weights of a checkpoint fit the model its config builds: the same
    names, shapes and dtypes, finite values."""
    import torch

    missing, unknown = sorted(set(expected) - set(weights)), sorted(set(weights) - set(expected))
    if missing or unknown:
        what = f"no weight {missing[0]!r}" if missing else f"an unknown weight {unknown[0]!r}"
        raise ValueError(f"{source}: the weights do not fit the model of its config ({what})")
    for name, want in expected.items():
        got = weights[name]
        if not isinstance(got, torch.Tensor) or got.shape != want.shape or got.dtype != want.dtype:
            found = f"{tuple(got.shape)} {got.dtype}" if isinstance(got, torch.Tensor) else type(got).__name__
            raise ValueError(f"{source}: weight {name!r} is {found}, the model needs {tuple(want.shape)} {want.dtype}")
        if got.is_floating_point() and not torch.isfinite(got).all():
            raise ValueError(f"{source}: weight {name!r} holds NaN or inf")


__all__ = [
    "DETECTORS",
    "Detector",
    "detector_of_checkpoint",
    "detector_of_config",
    "get_detector",
    "load_checkpoint",
    "load_model",
    "resolve_detector",
]
