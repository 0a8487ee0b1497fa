"""Road users: parked and moving cars, pedestrians and cyclists.

A share of the parked cars stays in place in every traversal (drawn with the
town's layout, :func:`persistent_parked_cars`). The others are drawn per
traversal (:func:`draw_road_users`): moving cars in every lane (those in the
ego's own lane follow the route at the ego's speed), parked cars in the free
parking slots, pedestrians walking or standing on sidewalks and crossing at
intersections, cyclists in the bike lanes. Where they are at a given time is
:meth:`rote.sim.drive.TraversalPlan.objects_at`; :func:`non_overlapping` keeps
those that would overlap the ego or each other out of a scan.

The draws happen in a fixed order (that of the steps in
:func:`draw_road_users`): a simulated dataset is a function of its seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rote.geometry.boxes import box_corners
from rote.sim import objects as obj
from rote.sim.presets import Preset
from rote.sim.town import (
    CAR,
    CURB_HEIGHT,
    CYCLIST,
    LANE_OFFSET,
    PEDESTRIAN,
    REFLECTIVITY,
    ParkingSlot,
    Placed,
    Street,
    block_bounds,
    block_sides,
)

if TYPE_CHECKING:
    from rote.sim.world import World

__all__ = [
    "EGO_SIZE",
    "FOLLOW",
    "MAX_OBJECTS_PER_TRAVERSAL",
    "PINGPONG",
    "STATIC",
    "WRAP",
    "Movers",
    "RoadUser",
    "draw_road_users",
    "persistent_parked_cars",
]

EGO_SIZE = (4.6, 1.9)  # footprint of the ego vehicle, for keeping others clear of it
MAX_OBJECTS_PER_TRAVERSAL = 60000  # instance ids are 16-bit in point_labels

# Motion kinds.
STATIC, WRAP, PINGPONG, FOLLOW = 0, 1, 2, 3


@dataclass
class RoadUser:
    """One road user of a traversal and how it moves (a row of :class:`Movers`)."""

    cls: int
    kind: int  # STATIC, WRAP, PINGPONG or FOLLOW
    origin: np.ndarray  # (2,) STATIC: position; WRAP / PINGPONG: start of the path
    direction: np.ndarray  # (2,) unit vector of the path (STATIC: facing)
    length: float  # path length (WRAP, PINGPONG)
    speed: float  # m/s along the path (FOLLOW: the route)
    u0: float  # start position along the path (FOLLOW: arc offset from the ego)
    size: np.ndarray  # (3,) l, w, h
    mesh: obj.Mesh  # local frame
    priority: int  # lower wins when two objects would overlap
    category: str  # "moving", "parked", "walking", "standing", "crossing"
    lateral: float = 0.0  # FOLLOW: offset from the route centre line
    reflectivity: float | None = None  # None: the class's (REFLECTIVITY)
    base: float = 0.0  # height of the surface it stands on (road 0, sidewalk CURB_HEIGHT)

    def __post_init__(self):
        if self.reflectivity is None:
            self.reflectivity = REFLECTIVITY[self.cls]


@dataclass
class Movers:
    """Road users of one traversal, as arrays (one row per object)."""

    instance: np.ndarray  # uint16 ids, unique within the traversal (and distinct from persistent ones)
    cls: np.ndarray
    kind: np.ndarray
    origin: np.ndarray  # (K, 2): STATIC: position; WRAP / PINGPONG: start of the path
    direction: np.ndarray  # (K, 2) unit vector of the path (STATIC: facing)
    length: np.ndarray  # path length (WRAP, PINGPONG)
    speed: np.ndarray  # m/s along the path (FOLLOW: the route)
    u0: np.ndarray  # start position along the path (FOLLOW: arc offset from the ego)
    lateral: np.ndarray  # FOLLOW: offset from the route centre line
    size: np.ndarray  # (K, 3) l, w, h
    reflectivity: np.ndarray
    priority: np.ndarray  # lower wins when two objects would overlap
    base: np.ndarray  # height of the surface it stands on (road 0, sidewalk CURB_HEIGHT)
    meshes: list  # local-frame meshes
    category: list  # "moving", "parked", "walking", "standing", "crossing"


@dataclass
class Lane:
    """One direction of a street: where its path starts, which way it runs."""

    origin: np.ndarray  # the street's centre line where the lane's traffic enters
    direction: np.ndarray  # unit vector of travel
    right: np.ndarray  # unit vector to the right of travel (right-hand traffic)
    length: float


# --------------------------------------------------------------------------- parked cars


def parked_car(rng, preset: Preset, slot: ParkingSlot, instance: int) -> Placed:
    """A car of the preset's sizes in `slot`, shifted and turned a little."""
    size = preset.car.sample(rng)
    size[0] = min(size[0], slot.length - 0.4)
    mesh, dims = obj.car_mesh(size, rng)
    room = max(0.0, (slot.length - dims[0] - 0.2) / 2)
    c, s = np.cos(slot.heading), np.sin(slot.heading)
    shift = rng.uniform(-room, room)
    lateral = rng.uniform(-0.15, 0.15)
    xy = slot.xy + shift * np.array([c, s]) + lateral * np.array([-s, c])
    heading = slot.heading + rng.normal(0, 0.03)
    return Placed(instance, CAR, xy, float(heading), dims, mesh, float(rng.uniform(0.05, 0.6)))


def persistent_parked_cars(rng, preset: Preset, slots: list[ParkingSlot]) -> tuple[set, list[Placed]]:
    """The parked cars that stay in every traversal: the indices of their slots
    and the cars (instance ids 1, 2, ...)."""
    tr = preset.traffic
    p = tr.parking_occupancy * tr.persistent_share
    chosen = np.flatnonzero(rng.random(len(slots)) < p)
    cars = []
    for k, idx in enumerate(chosen):
        cars.append(parked_car(rng, preset, slots[idx], instance=k + 1))
    return set(int(i) for i in chosen), cars


def parked_cars(rng, world: World) -> list[RoadUser]:
    """Cars of this traversal in the slots the persistent ones leave free."""
    tr = world.preset.traffic
    # The occupancy of the free slots that makes the overall one tr.parking_occupancy.
    tr_occ = (
        tr.parking_occupancy * (1 - tr.persistent_share) / max(1e-9, 1 - tr.parking_occupancy * tr.persistent_share)
    )
    users = []
    for k, slot in enumerate(world.parking):
        if k in world.persistent_slots or rng.random() >= tr_occ:
            continue
        pc = parked_car(rng, world.preset, slot, 0)
        users.append(
            RoadUser(
                cls=CAR,
                kind=STATIC,
                origin=pc.xy,
                direction=np.array([np.cos(pc.heading), np.sin(pc.heading)]),
                length=0.0,
                speed=0.0,
                u0=0.0,
                size=pc.size,
                mesh=pc.mesh,
                priority=0,
                category="parked",
                reflectivity=pc.reflectivity,
            )
        )
    return users


# --------------------------------------------------------------------------- moving traffic


def _car(rng, preset: Preset):
    """Mesh and box size of a car of the preset's sizes."""
    mesh, dims = obj.car_mesh(preset.car.sample(rng), rng)
    return mesh, dims


def following_cars(rng, world: World, ego_speed: float) -> list[RoadUser]:
    """Cars ahead of and behind the ego in its lane, following the route at its speed."""
    tr = world.preset.traffic
    offsets = []
    u = 12.0 + rng.exponential(tr.car_gap)
    while u < world.route.length:
        offsets.append(u)
        u += 9.0 + rng.exponential(tr.car_gap)
    u = -(12.0 + rng.exponential(tr.car_gap))
    while u > -world.route.length:
        offsets.append(u)
        u -= 9.0 + rng.exponential(tr.car_gap)
    users = []
    for off in offsets:
        mesh, dims = _car(rng, world.preset)
        users.append(
            RoadUser(
                cls=CAR,
                kind=FOLLOW,
                origin=np.zeros(2),
                direction=np.zeros(2),
                length=0.0,
                speed=ego_speed,
                u0=off,
                size=dims,
                mesh=mesh,
                priority=1,
                category="moving",
                lateral=-LANE_OFFSET + rng.normal(0, 0.1),
                reflectivity=rng.uniform(0.05, 0.6),
            )
        )
    return users


def route_lanes(world: World) -> set:
    """(street index, direction sign) of the lanes the ego drives in."""
    lanes = set()
    way = world.route.waypoints
    for a, b in zip(way[:-1], way[1:]):
        d = b - a
        axis = 0 if abs(d[0]) > abs(d[1]) else 1
        coord = a[1] if axis == 0 else a[0]
        sign = 1 if d[axis] > 0 else -1
        for si, st in enumerate(world.streets):
            if st.axis == axis and abs(st.coord - coord) < 1e-6:
                lanes.add((si, sign))
    return lanes


def _lane(st: Street, sign: int) -> Lane:
    direction = np.array([1.0, 0.0]) if st.axis == 0 else np.array([0.0, 1.0])
    direction = direction * sign
    right = np.array([direction[1], -direction[0]])
    origin = st.point(0.0) if sign > 0 else st.point(st.length)
    return Lane(origin, direction, right, st.length)


def lane_traffic(rng, world: World) -> list[RoadUser]:
    """Moving cars and cyclists in both directions of every street; the ego's own
    lanes get no cars here (the FOLLOW cars fill them)."""
    ego_lanes = route_lanes(world)
    users = []
    for si, st in enumerate(world.streets):
        for sign in (1, -1):
            lane = _lane(st, sign)
            if (si, sign) not in ego_lanes:
                users += _lane_cars(rng, world.preset, lane)
            users += _lane_cyclists(rng, world.preset, lane)
    return users


def _lane_cars(rng, preset: Preset, lane: Lane) -> list[RoadUser]:
    """Cars along a lane at one speed, wrapping around at its end."""
    tr = preset.traffic
    speed = rng.uniform(*tr.car_speed)
    u = rng.uniform(0, tr.car_gap)
    users = []
    while u < lane.length:
        mesh, dims = _car(rng, preset)
        users.append(
            RoadUser(
                cls=CAR,
                kind=WRAP,
                origin=lane.origin + lane.right * (LANE_OFFSET + rng.normal(0, 0.1)),
                direction=lane.direction,
                length=lane.length,
                speed=speed,
                u0=u,
                size=dims,
                mesh=mesh,
                priority=4,
                category="moving",
                reflectivity=rng.uniform(0.05, 0.6),
            )
        )
        u += dims[0] + 5.0 + rng.exponential(tr.car_gap)
    return users


def _lane_cyclists(rng, preset: Preset, lane: Lane) -> list[RoadUser]:
    """Cyclists in a lane's bike lane, one speed per lane, at least 4 m apart."""
    tr = preset.traffic
    n_cyc = rng.poisson(tr.cyclists_per_km * lane.length / 1000)
    speed = rng.uniform(*tr.cyclist_speed)
    us = np.sort(rng.uniform(0, lane.length, n_cyc))
    last = -np.inf
    users = []
    for u in us:
        if u - last < 4.0:
            continue
        last = u
        mesh, dims = obj.cyclist_mesh(preset.cyclist.sample(rng), rng)
        off = preset.town.road_half_width - 2.9 + rng.normal(0, 0.1)
        users.append(
            RoadUser(
                cls=CYCLIST,
                kind=WRAP,
                origin=lane.origin + lane.right * off,
                direction=lane.direction,
                length=lane.length,
                speed=speed,
                u0=u,
                size=dims,
                mesh=mesh,
                priority=3,
                category="moving",
            )
        )
    return users


# --------------------------------------------------------------------------- pedestrians


def sidewalk_pedestrians(rng, world: World) -> list[RoadUser]:
    """Pedestrians on every side of every block, walking back and forth or standing."""
    tr = world.preset.traffic
    users = []
    for bounds in block_bounds(world.xs, world.ys, world.preset.town.road_half_width):
        for start, d, n, length in block_sides(*bounds):
            for _ in range(rng.poisson(tr.pedestrians_per_100m * length / 100)):
                users.append(_sidewalk_pedestrian(rng, world.preset, start, d, n, length))
    return users


def _sidewalk_pedestrian(rng, preset: Preset, start, d, n, length) -> RoadUser:
    """One pedestrian on the sidewalk that runs from `start` along `d` (`n`: into the block)."""
    tr = preset.traffic
    lat = rng.uniform(1.5, max(1.6, preset.town.sidewalk_width - 0.5))  # the walkway, clear of poles and trees
    standing = rng.random() < tr.standing_share
    mesh, dims = obj.pedestrian_mesh(preset.pedestrian.sample(rng), rng, walking=not standing)
    u = rng.uniform(2.0, length - 2.0)
    if standing:
        ang = rng.uniform(0, 2 * np.pi)
        return RoadUser(
            cls=PEDESTRIAN,
            kind=STATIC,
            origin=start + d * u + n * lat,
            direction=np.array([np.cos(ang), np.sin(ang)]),
            length=0.0,
            speed=0.0,
            u0=0.0,
            size=dims,
            mesh=mesh,
            priority=2,
            category="standing",
            base=CURB_HEIGHT,
        )
    return RoadUser(
        cls=PEDESTRIAN,
        kind=PINGPONG,
        origin=start + d * 2.0 + n * lat,
        direction=d,
        length=length - 4.0,
        speed=rng.uniform(0.8, 1.6),
        u0=u - 2.0,
        size=dims,
        mesh=mesh,
        priority=2,
        category="walking",
        base=CURB_HEIGHT,
    )


def crossing_pedestrians(rng, world: World) -> list[RoadUser]:
    """Pedestrians going back and forth over the crosswalks on both sides of
    every intersection, across both streets."""
    p = world.preset
    hw = p.town.road_half_width
    users = []
    for x in world.xs:
        for y in world.ys:
            for d in (np.array([1.0, 0]), np.array([0, 1.0])):
                for side in (-1, 1):
                    for _ in range(rng.poisson(p.traffic.crossing_pedestrians / 2)):
                        # Crosswalk across the street running along `d`, beside the junction.
                        across = np.array([-d[1], d[0]])
                        c = np.array([x, y]) + d * side * (hw + 2.0 + rng.uniform(-0.6, 0.6))
                        mesh, dims = obj.pedestrian_mesh(p.pedestrian.sample(rng), rng)
                        length = 2 * hw - 0.8  # curb to curb, on the road surface
                        users.append(
                            RoadUser(
                                cls=PEDESTRIAN,
                                kind=PINGPONG,
                                origin=c - across * length / 2,
                                direction=across,
                                length=length,
                                speed=rng.uniform(1.0, 1.6),
                                u0=rng.uniform(0, 2 * length),
                                size=dims,
                                mesh=mesh,
                                priority=2,
                                category="crossing",
                            )
                        )
    return users


# --------------------------------------------------------------------------- one traversal's road users


def draw_road_users(rng, world: World, ego_speed: float) -> Movers:
    """All road users of one traversal but the persistent parked cars, drawn from
    `rng` in this order: cars following the route, lane traffic, parked cars,
    pedestrians on the sidewalks, pedestrians crossing."""
    users = following_cars(rng, world, ego_speed)
    users += lane_traffic(rng, world)
    users += parked_cars(rng, world)
    users += sidewalk_pedestrians(rng, world)
    users += crossing_pedestrians(rng, world)
    return as_movers(users, first_id=world.num_persistent + 1)


def as_movers(users: list[RoadUser], first_id: int) -> Movers:
    """The road users as arrays, with instance ids from `first_id` on."""
    if len(users) + first_id > MAX_OBJECTS_PER_TRAVERSAL:
        raise ValueError(
            f"the world has too many road users per traversal ({len(users)}) for 16-bit instance ids; "
            "use a shorter route"
        )
    k = len(users)
    return Movers(
        instance=np.arange(first_id, first_id + k, dtype=np.uint16),
        cls=np.array([r.cls for r in users], np.uint16),
        kind=np.array([r.kind for r in users], np.int8),
        origin=np.array([r.origin for r in users], float).reshape(k, 2),
        direction=np.array([r.direction for r in users], float).reshape(k, 2),
        length=np.array([r.length for r in users], float),
        speed=np.array([r.speed for r in users], float),
        u0=np.array([r.u0 for r in users], float),
        lateral=np.array([r.lateral for r in users], float),
        size=np.array([r.size for r in users], float).reshape(k, 3),
        reflectivity=np.array([r.reflectivity for r in users], float),
        priority=np.array([r.priority for r in users], np.int8),
        base=np.array([r.base for r in users], float),
        meshes=[r.mesh for r in users],
        category=[r.category for r in users],
    )


# --------------------------------------------------------------------------- keeping road users apart


def footprint(xy, heading, lw):
    """(4, 2) footprint of a road user: its box's bottom corners seen from above."""
    box = np.array([[xy[0], xy[1], 0.0, lw[0], lw[1], 1.0, heading]])
    return box_corners(box)[0, :4, :2]


def overlap(a, b) -> bool:
    """Separating-axis test of two convex quads (4, 2)."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-e[1], e[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def non_overlapping(xy, heading, lw, ego_xy, ego_heading, margin: float = 0.3) -> np.ndarray:
    """Greedy: keep an object unless its footprint (grown by `margin`)
    overlaps the ego's or one already kept. Input is in priority order."""
    n = len(xy)
    keep = np.zeros(n, bool)
    if n == 0:
        return keep
    grown = lw + margin
    radius = np.linalg.norm(grown, axis=1) / 2
    ego = footprint(ego_xy, ego_heading, np.array(EGO_SIZE) + margin)
    ego_r = np.linalg.norm(np.array(EGO_SIZE) + margin) / 2
    kept_quads, kept_xy, kept_r = [], [], []
    for i in range(n):
        quad = None
        if np.linalg.norm(xy[i] - ego_xy) < radius[i] + ego_r:
            quad = footprint(xy[i], heading[i], grown[i])
            if overlap(quad, ego):
                continue
        clash = False
        if kept_xy:
            d = np.linalg.norm(np.array(kept_xy) - xy[i], axis=1)
            for j in np.flatnonzero(d < radius[i] + np.array(kept_r)):
                quad = footprint(xy[i], heading[i], grown[i]) if quad is None else quad
                if overlap(quad, kept_quads[j]):
                    clash = True
                    break
        if clash:
            continue
        keep[i] = True
        kept_quads.append(footprint(xy[i], heading[i], grown[i]) if quad is None else quad)
        kept_xy.append(xy[i])
        kept_r.append(radius[i])
    return keep
