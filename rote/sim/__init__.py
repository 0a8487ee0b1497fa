"""A procedural town driven through repeatedly, seen by a simulated LiDAR.

* :mod:`rote.sim.presets` -- domains (``kitti-like``, ``lyft-like``, ``ithaca-like``).
* :mod:`rote.sim.world` -- the town, the route and the road users of each traversal.
* :mod:`rote.sim.objects` -- triangle meshes (cars, pedestrians, cyclists, trees, ...).
* :mod:`rote.sim.lidar` -- ray casting with Open3D, noise, dropout, intensity.
* :mod:`rote.sim.writer` -- scans and labels written as a KITTI-layout dataset.
"""

from rote.sim.presets import PRESETS, CameraSpec, LidarSpec, Preset, SizeDist, TownSpec, TrafficSpec, get_preset
from rote.sim.world import World
from rote.sim.writer import ScanSimulator, SimulationResult, calibration, simulate

__all__ = [
    "PRESETS",
    "CameraSpec",
    "LidarSpec",
    "Preset",
    "ScanSimulator",
    "SimulationResult",
    "SizeDist",
    "TownSpec",
    "TrafficSpec",
    "World",
    "calibration",
    "get_preset",
    "simulate",
]
