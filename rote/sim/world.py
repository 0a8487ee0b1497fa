"""The simulated town of one preset and seed: :class:`World` puts together the
route (:mod:`rote.sim.route`), the static town (:mod:`rote.sim.town`), the
parked cars that stay in every traversal (:mod:`rote.sim.traffic`) and hands
out the traversals (:mod:`rote.sim.drive`).

Layout (all seeded, identical in every traversal):

* a grid of streets (two lanes, a bike lane and a parking strip on each
  side, curbs) with blocks between them: raised sidewalks, building rows
  with gaps, walls closing some gaps, street lights, traffic signs, trees
  and bushes;
* a route along the streets, a staircase of eastward and northward legs
  with rounded turns, so that the start and the end of the route lie in
  different parts of the town (train / val regions);
* parked cars that stay in place in every traversal (a share of the
  parked cars, as in real towns).

Per traversal t (seeded from (seed, t)): the ego vehicle's speed, lateral
offset in its lane and start point; moving cars in every lane (those in
the ego's own lane follow the route at the ego's speed), parked cars in
the free parking slots, pedestrians walking or standing on sidewalks and
crossing at intersections, cyclists in the bike lanes. Objects move during
the traversal; :meth:`TraversalPlan.objects_at` gives where each is when a
scan is taken.

Coordinates: world x east, y north, z up; the road surface is z = 0.

The names below that now live in the modules above are re-exported here,
where code has imported them from.
"""

from __future__ import annotations

import zlib

import numpy as np

from rote.sim.drive import ObjectState, TraversalPlan
from rote.sim.presets import Preset
from rote.sim.route import TURN_RADIUS, Route, route_for
from rote.sim.town import (
    BUILDING,
    CAR,
    CLASS_NAMES,
    CURB_HEIGHT,
    CYCLIST,
    LANE_OFFSET,
    PEDESTRIAN,
    POLE,
    REFLECTIVITY,
    ROAD,
    SIDEWALK,
    TERRAIN,
    VEGETATION,
    WALL,
    ParkingSlot,
    Placed,
    StaticScene,
    Street,
    build_static_scene,
    parking_slots,
    seeded_rng,
    street_grid,
)
from rote.sim.traffic import (
    EGO_SIZE,
    FOLLOW,
    MAX_OBJECTS_PER_TRAVERSAL,
    PINGPONG,
    STATIC,
    WRAP,
    Movers,
    footprint,
    overlap,
    persistent_parked_cars,
)

__all__ = [
    "BUILDING",
    "CAR",
    "CLASS_NAMES",
    "CURB_HEIGHT",
    "CYCLIST",
    "EGO_SIZE",
    "FOLLOW",
    "LANE_OFFSET",
    "MAX_OBJECTS_PER_TRAVERSAL",
    "PEDESTRIAN",
    "PINGPONG",
    "POLE",
    "REFLECTIVITY",
    "ROAD",
    "SIDEWALK",
    "STATIC",
    "TERRAIN",
    "TURN_RADIUS",
    "VEGETATION",
    "WALL",
    "WRAP",
    "Movers",
    "ObjectState",
    "ParkingSlot",
    "Placed",
    "Route",
    "StaticScene",
    "Street",
    "TraversalPlan",
    "World",
    "seeded_rng",
]

# The names the tests have used from here.
_footprint, _overlap = footprint, overlap


class World:
    """The town of one preset and seed. Cheap to construct (layout only);
    :meth:`static_scene` builds the triangles on first use."""

    def __init__(self, preset: Preset, seed: int = 0):
        self.preset = preset
        self.seed = int(seed)
        # Each preset is its own city: the layout seed mixes in the preset name.
        self._city = zlib.crc32(preset.name.encode())
        town = preset.town
        self.route = route_for(town.block_x, town.block_y, preset.route_length)
        self.xs, self.ys, self.streets = street_grid(self.route.waypoints, town)
        self._static = None
        rng = seeded_rng(self.seed, self._city, 0)
        self.parking = parking_slots(self.streets, self.xs, self.ys, town, preset.traffic.parking_slot)
        self.persistent_slots, self.persistent = persistent_parked_cars(rng, preset, self.parking)
        # The static triangles are drawn after the persistent cars, from where their draws left off.
        self._layout_rng_state = rng.bit_generator.state

    @property
    def city(self) -> int:
        """The preset's city: a key of every seed drawn for this world."""
        return self._city

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return float(self.xs[0]), float(self.xs[-1]), float(self.ys[0]), float(self.ys[-1])

    @property
    def num_persistent(self) -> int:
        return len(self.persistent)

    def static_scene(self) -> StaticScene:
        if self._static is None:
            rng = np.random.default_rng()
            rng.bit_generator.state = self._layout_rng_state
            self._static = build_static_scene(rng, self.preset.town, self.xs, self.ys, self.persistent)
        return self._static

    def traversal(self, t: int) -> TraversalPlan:
        return TraversalPlan(self, int(t))
