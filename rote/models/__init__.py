"""3D detectors on rote's core: PointRCNN (:class:`PointRCNN`, configs from
:func:`load_config`) and PV-RCNN (:class:`PVRCNN`, :func:`load_pvrcnn_config`),
their building blocks, and :mod:`rote.models.detectors`, which maps a detector
name (``pointrcnn``, ``pvrcnn``) to its class and config loader and reads any
rote checkpoint (:func:`load_checkpoint`, :func:`load_model`). The ``paper``
and ``small`` configs of each ship in ``rote/configs/``."""

from rote.models.config import BUILTIN, CONFIG_DIR, load_config
from rote.models.detectors import DETECTORS, Detector, get_detector, load_checkpoint, load_model
from rote.models.pointrcnn import PointRCNN
from rote.models.pvrcnn import PVRCNN, load_pvrcnn_config

__all__ = [
    "BUILTIN",
    "CONFIG_DIR",
    "DETECTORS",
    "Detector",
    "PVRCNN",
    "PointRCNN",
    "get_detector",
    "load_checkpoint",
    "load_config",
    "load_model",
    "load_pvrcnn_config",
]
