"""3D detectors on rote's core: PointRCNN (:class:`PointRCNN`), its PointNet++
blocks (:mod:`rote.models.pointnet2`), box coding and the YAML configs
(:func:`load_config`; ``paper`` and ``small`` ship in ``rote/configs/``)."""

from .config import BUILTIN, CONFIG_DIR, load_config
from .pointrcnn import PointRCNN, load_checkpoint
from .pvrcnn import PVRCNN, load_pvrcnn_config  # noqa: F401 (PV-RCNN, rote/configs/pvrcnn_*.yaml)

__all__ = ["BUILTIN", "CONFIG_DIR", "PointRCNN", "load_checkpoint", "load_config"]
