"""A procedural town driven through repeatedly, seen by a simulated LiDAR.

* :mod:`rote.sim.presets` -- domains (``kitti-like``, ``lyft-like``, ``ithaca-like``).
* :mod:`rote.sim.world` -- :class:`World`: the town of a preset and seed, and its traversals.
* :mod:`rote.sim.route` -- the route: a staircase along the streets with rounded corners.
* :mod:`rote.sim.town` -- the static town: streets, parking slots, blocks, buildings, furniture.
* :mod:`rote.sim.traffic` -- road users: parked and moving cars, pedestrians, cyclists.
* :mod:`rote.sim.drive` -- one traversal: the ego's poses and where the road users are at each scan.
* :mod:`rote.sim.objects` -- triangle meshes (cars, pedestrians, cyclists, trees, ...).
* :mod:`rote.sim.lidar` -- ray casting with Open3D, noise, dropout, intensity.
* :mod:`rote.sim.writer` -- scans and labels written as a KITTI-layout dataset.
"""

from rote.sim.presets import WORLD_PRESETS, CameraSpec, LidarSpec, Preset, SizeDist, TownSpec, TrafficSpec, get_preset
from rote.sim.world import World
from rote.sim.writer import ScanSimulator, SimulationResult, calibration, simulate

__all__ = [
    "WORLD_PRESETS",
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


def __getattr__(name):
    if name == "PRESETS":  # the old name (deprecated)
        from rote.sim import presets

        return presets.PRESETS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
