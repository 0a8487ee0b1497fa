"""Domain presets of the simulator: sensor, camera, object sizes, town style
and traffic of one "city".

* ``kitti-like`` (the source domain): a Velodyne HDL-64E-like sensor
  (64 beams, +2 to -24.9 degrees) at 1.73 m, European-sized cars
  (about 3.9 x 1.6 x 1.56 m), narrow streets with tall, closed facades.
* ``lyft-like`` (a target): a 40-beam sensor with a Pandar40-like beam table
  (dense around the horizon, +15 to -25 degrees) at 2.0 m, US-sized cars
  (about 4.7 x 1.9 x 1.7 m), wide suburban streets with low buildings and
  many trees, more pedestrians and cyclists.
* ``ithaca-like`` (a target): a 128-beam sensor (+15 to -25 degrees) at
  1.85 m, US-sized cars, a leafy small-town layout.

Presets are frozen dataclasses; derive variants with
``dataclasses.replace`` (or :func:`get_preset` with overrides).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rote.utils.deprecation import warn_renamed_attribute


@dataclass(frozen=True)
class LidarSpec:
    elevations_deg: tuple  # beam table, degrees above the horizon (top beam first)
    azimuth_steps: int  # firings per revolution
    max_range: float  # metres
    min_range: float
    range_noise: float  # std of the Gaussian range noise, metres
    dropout: float  # share of returns lost at short range (5x at max_range, 2x on dark surfaces)
    height: float  # sensor height above the road, metres

    @property
    def num_beams(self) -> int:
        return len(self.elevations_deg)


@dataclass(frozen=True)
class CameraSpec:
    """The front camera whose field of view limits the labels (as in KITTI)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    forward: float = 0.27  # camera position relative to the LiDAR, metres (x forward)
    down: float = 0.08  # (below the LiDAR)
    baseline_tx: float = 44.86  # P2[0, 3] (KITTI: cam 2 is 6 cm beside the reference camera)


@dataclass(frozen=True)
class SizeDist:
    """Box size (length, width, height) ~ Normal(mean, std), clipped at 2.5 std."""

    mean: tuple
    std: tuple

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        m, s = np.asarray(self.mean, float), np.asarray(self.std, float)
        return m + s * np.clip(rng.standard_normal(3), -2.5, 2.5)


@dataclass(frozen=True)
class TownSpec:
    block_x: float  # street spacing along x (metres between street centre lines)
    block_y: float
    road_half_width: float  # centre line to curb
    sidewalk_width: float
    setback: tuple  # building front from the back of the sidewalk, (min, max)
    building_width: tuple  # along the street
    building_depth: tuple
    building_height: tuple
    building_gap: tuple  # gaps between buildings
    gap_probability: float  # chance that a gap follows a building (else they touch)
    wall_probability: float  # chance that a gap is closed by a wall
    tree_spacing: float  # mean distance between street trees (0: none)
    bush_spacing: float
    pole_spacing: float  # street lights
    sign_spacing: float  # traffic-sign poles


@dataclass(frozen=True)
class TrafficSpec:
    car_gap: float  # mean gap between moving cars in a lane, metres
    car_speed: tuple  # m/s
    parking_slot: float  # length of a parking slot
    parking_occupancy: float  # share of slots with a car, per traversal
    persistent_share: float  # share of parked cars that stay in place in every traversal
    pedestrians_per_100m: float  # per 100 m of sidewalk
    standing_share: float  # pedestrians that do not walk during the traversal
    crossing_pedestrians: float  # mean pedestrians per crosswalk
    cyclists_per_km: float  # per km of lane
    cyclist_speed: tuple


@dataclass(frozen=True)
class Preset:
    name: str
    description: str
    lidar: LidarSpec
    camera: CameraSpec
    car: SizeDist
    pedestrian: SizeDist
    cyclist: SizeDist
    town: TownSpec
    traffic: TrafficSpec
    route_length: float = 500.0  # metres of driving per traversal
    traversals: int = 5
    scan_interval: float = 0.5  # seconds between stored scans
    ego_speed: tuple = (8.0, 12.0)  # m/s, drawn per traversal
    lateral_std: float = 0.3  # lateral offset of the ego in its lane, per traversal
    val_fraction: float = 0.35  # end of the route kept for validation
    split_gap: float = 60.0  # metres of route between train and val that belong to neither (<= 1/4 route)
    label_range: float = 80.0  # objects farther than this from the sensor get no label


# Velodyne HDL-64E: two blocks of 32 lasers (+2..-8.33 and -8.83..-24.9 degrees).
_HDL64 = tuple(np.round(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]), 3).tolist())
# Hesai Pandar40-like: sparse at the top and bottom, 1/3 degree around the horizon.
_P40 = tuple(
    np.round(
        np.concatenate(
            [[15, 11, 8, 5, 3], np.linspace(2.0, -6.0, 25), [-7, -8, -9, -10, -11, -12, -13, -14, -19, -25]]
        ),
        3,
    ).tolist()
)
# 128 beams, densest between +3 and -8 degrees.
_B128 = tuple(
    np.round(
        np.concatenate([np.linspace(15.0, 3.5, 24), np.linspace(3.2, -8.0, 80), np.linspace(-8.6, -25.0, 24)]), 3
    ).tolist()
)

_KITTI_CAMERA = CameraSpec(width=1242, height=375, fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854)

WORLD_PRESETS: dict = {
    "kitti-like": Preset(
        name="kitti-like",
        description="source domain: HDL-64E-like 64 beams at 1.73 m, European cars (3.9 x 1.6 x 1.56 m)",
        lidar=LidarSpec(
            _HDL64, azimuth_steps=2048, max_range=120.0, min_range=2.0, range_noise=0.02, dropout=0.04, height=1.73
        ),
        camera=_KITTI_CAMERA,
        car=SizeDist((3.9, 1.6, 1.56), (0.35, 0.09, 0.12)),
        pedestrian=SizeDist((0.84, 0.66, 1.76), (0.12, 0.08, 0.09)),
        cyclist=SizeDist((1.76, 0.60, 1.73), (0.12, 0.05, 0.07)),
        town=TownSpec(
            block_x=90.0,
            block_y=70.0,
            road_half_width=7.0,
            sidewalk_width=3.0,
            setback=(0.0, 1.0),
            building_width=(8.0, 24.0),
            building_depth=(10.0, 18.0),
            building_height=(8.0, 22.0),
            building_gap=(2.0, 7.0),
            gap_probability=0.35,
            wall_probability=0.5,
            tree_spacing=28.0,
            bush_spacing=40.0,
            pole_spacing=30.0,
            sign_spacing=70.0,
        ),
        traffic=TrafficSpec(
            car_gap=45.0,
            car_speed=(6.0, 12.0),
            parking_slot=6.0,
            parking_occupancy=0.35,
            persistent_share=0.2,
            pedestrians_per_100m=1.0,
            standing_share=0.3,
            crossing_pedestrians=0.3,
            cyclists_per_km=3.0,
            cyclist_speed=(3.0, 6.0),
        ),
    ),
    "lyft-like": Preset(
        name="lyft-like",
        description="target domain: 40 beams (Pandar40-like) at 2.0 m, US cars (4.7 x 1.9 x 1.7 m), "
        "more pedestrians and cyclists",
        lidar=LidarSpec(
            _P40, azimuth_steps=1800, max_range=100.0, min_range=2.0, range_noise=0.03, dropout=0.08, height=2.0
        ),
        camera=CameraSpec(width=1224, height=1024, fx=880.0, fy=880.0, cx=612.0, cy=512.0, baseline_tx=0.0),
        car=SizeDist((4.7, 1.9, 1.7), (0.45, 0.12, 0.18)),
        pedestrian=SizeDist((0.80, 0.77, 1.78), (0.13, 0.10, 0.10)),
        cyclist=SizeDist((1.78, 0.66, 1.72), (0.13, 0.06, 0.08)),
        town=TownSpec(
            block_x=110.0,
            block_y=80.0,
            road_half_width=8.0,
            sidewalk_width=3.5,
            setback=(1.0, 6.0),
            building_width=(10.0, 30.0),
            building_depth=(10.0, 22.0),
            building_height=(4.0, 12.0),
            building_gap=(3.0, 12.0),
            gap_probability=0.7,
            wall_probability=0.35,
            tree_spacing=16.0,
            bush_spacing=20.0,
            pole_spacing=35.0,
            sign_spacing=60.0,
        ),
        traffic=TrafficSpec(
            car_gap=40.0,
            car_speed=(6.0, 13.0),
            parking_slot=6.5,
            parking_occupancy=0.3,
            persistent_share=0.2,
            pedestrians_per_100m=2.0,
            standing_share=0.3,
            crossing_pedestrians=0.8,
            cyclists_per_km=8.0,
            cyclist_speed=(3.0, 6.0),
        ),
    ),
    "ithaca-like": Preset(
        name="ithaca-like",
        description="target domain: 128 beams at 1.85 m, US cars, leafy small town",
        lidar=LidarSpec(
            _B128, azimuth_steps=1500, max_range=120.0, min_range=2.0, range_noise=0.02, dropout=0.04, height=1.85
        ),
        camera=CameraSpec(width=1920, height=1208, fx=1400.0, fy=1400.0, cx=960.0, cy=604.0, baseline_tx=0.0),
        car=SizeDist((4.55, 1.85, 1.65), (0.45, 0.12, 0.17)),
        pedestrian=SizeDist((0.80, 0.72, 1.76), (0.13, 0.10, 0.10)),
        cyclist=SizeDist((1.78, 0.64, 1.72), (0.13, 0.06, 0.08)),
        town=TownSpec(
            block_x=120.0,
            block_y=90.0,
            road_half_width=7.5,
            sidewalk_width=2.5,
            setback=(4.0, 12.0),
            building_width=(10.0, 22.0),
            building_depth=(10.0, 16.0),
            building_height=(5.0, 10.0),
            building_gap=(6.0, 18.0),
            gap_probability=0.85,
            wall_probability=0.2,
            tree_spacing=12.0,
            bush_spacing=15.0,
            pole_spacing=40.0,
            sign_spacing=80.0,
        ),
        traffic=TrafficSpec(
            car_gap=60.0,
            car_speed=(6.0, 12.0),
            parking_slot=6.5,
            parking_occupancy=0.25,
            persistent_share=0.2,
            pedestrians_per_100m=1.2,
            standing_share=0.3,
            crossing_pedestrians=0.4,
            cyclists_per_km=4.0,
            cyclist_speed=(3.0, 6.0),
        ),
    ),
}


def get_preset(name_or_preset, **overrides) -> Preset:
    """A preset by name (or a Preset), with top-level fields replaced by
    `overrides` (e.g. ``traversals=3``, ``route_length=200``). Nested specs
    can be replaced with ``dataclasses.replace`` too:
    ``lidar=dataclasses.replace(p.lidar, azimuth_steps=512)``."""
    if isinstance(name_or_preset, Preset):
        preset = name_or_preset
    else:
        try:
            preset = WORLD_PRESETS[str(name_or_preset)]
        except KeyError:
            raise ValueError(f"unknown preset {name_or_preset!r}; known: {', '.join(WORLD_PRESETS)}") from None
    fields = {f.name for f in dataclasses.fields(Preset)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ValueError(f"unknown preset field(s) {', '.join(bad)}; fields: {', '.join(sorted(fields))}")
    preset = dataclasses.replace(preset, **overrides) if overrides else preset
    validate_preset(preset)
    return preset


MAX_ROUTE_LENGTH = 1e6  # m: a longer route is a typo (and would take weeks to simulate)


def validate_preset(p: Preset) -> None:
    def positive(name, value):
        try:
            ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and 0 < value < np.inf
        except TypeError:  # e.g. a complex number
            ok = False
        if not ok:
            raise ValueError(f"preset {p.name}: {name} must be a positive finite number, got {value!r}")

    if isinstance(p.traversals, bool) or int(p.traversals) != p.traversals or p.traversals < 1:
        raise ValueError(f"preset {p.name}: traversals must be a positive integer, got {p.traversals!r}")
    positive("route_length", p.route_length)
    if p.route_length < 20:
        raise ValueError(f"preset {p.name}: route_length must be at least 20 m, got {p.route_length}")
    if p.route_length > MAX_ROUTE_LENGTH:
        raise ValueError(
            f"preset {p.name}: route_length must be at most {MAX_ROUTE_LENGTH / 1000:g} km, got {p.route_length}"
        )
    positive("scan_interval", p.scan_interval)
    lo, hi = p.ego_speed
    if not (0 < lo <= hi):
        raise ValueError(f"preset {p.name}: ego_speed must be (min, max) with 0 < min <= max, got {p.ego_speed}")
    if not 0 <= p.val_fraction < 1:
        raise ValueError(f"preset {p.name}: val_fraction must be in [0, 1), got {p.val_fraction}")
    if p.split_gap < 0 or p.lateral_std < 0:
        raise ValueError(f"preset {p.name}: split_gap and lateral_std must be >= 0")
    lidar = p.lidar
    if lidar.num_beams < 1 or int(lidar.azimuth_steps) < 8:
        raise ValueError(f"preset {p.name}: the LiDAR needs at least 1 beam and 8 azimuth steps")
    if not all(-90 < e < 90 for e in lidar.elevations_deg):
        raise ValueError(f"preset {p.name}: beam elevations must lie in (-90, 90) degrees")
    positive("lidar.max_range", lidar.max_range)
    positive("lidar.height", lidar.height)
    if not 0 <= lidar.min_range < lidar.max_range:
        raise ValueError(f"preset {p.name}: lidar.min_range must be in [0, max_range)")
    if lidar.range_noise < 0 or not 0 <= lidar.dropout < 1:
        raise ValueError(f"preset {p.name}: range_noise must be >= 0 and dropout in [0, 1)")
    t = p.traffic
    for name in ("parking_occupancy", "persistent_share", "standing_share"):
        if not 0 <= getattr(t, name) <= 1:
            raise ValueError(f"preset {p.name}: traffic.{name} must be in [0, 1]")
    if p.town.road_half_width < 5.5:
        raise ValueError(f"preset {p.name}: town.road_half_width must be at least 5.5 m (two lanes and parking)")


def __getattr__(name):
    if name == "PRESETS":  # the old name
        warn_renamed_attribute(__name__, "PRESETS", "WORLD_PRESETS")
        return WORLD_PRESETS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
