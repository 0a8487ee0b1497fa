"""The simulated town, its route, and the road users of each traversal.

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
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from rote.geometry.boxes import box_corners
from rote.sim import objects as obj
from rote.sim.presets import Preset

# Point classes (see rote.data.POINT_CLASSES).
ROAD, SIDEWALK, BUILDING, WALL, POLE, VEGETATION, TERRAIN = 1, 2, 3, 4, 5, 6, 7
CAR, PEDESTRIAN, CYCLIST = 10, 11, 12
CLASS_NAMES = {CAR: "Car", PEDESTRIAN: "Pedestrian", CYCLIST: "Cyclist"}

# LiDAR reflectivity per class (objects draw their own around these).
REFLECTIVITY = {
    ROAD: 0.12,
    SIDEWALK: 0.22,
    BUILDING: 0.32,
    WALL: 0.36,
    POLE: 0.5,
    VEGETATION: 0.45,
    TERRAIN: 0.25,
    CAR: 0.3,
    PEDESTRIAN: 0.3,
    CYCLIST: 0.35,
}

CURB_HEIGHT = 0.15
LANE_OFFSET = 1.75  # lane centre from the street centre line
TURN_RADIUS = 12.0  # of the route's centre line at corners
EGO_SIZE = (4.6, 1.9)  # footprint of the ego vehicle, for keeping others clear of it
MAX_OBJECTS_PER_TRAVERSAL = 60000  # instance ids are 16-bit in point_labels


def seeded_rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *[int(k) for k in keys]]))


# --------------------------------------------------------------------------- route


@dataclass
class Route:
    """Centre line of the driven streets, sampled densely by arc length."""

    s: np.ndarray  # (M,) arc length
    xy: np.ndarray  # (M, 2)
    heading: np.ndarray  # (M,) unwrapped
    waypoints: np.ndarray  # (W, 2) corners (before rounding)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 2) and headings (n,) at arc lengths `s` (clamped to the route)."""
        s = np.clip(np.atleast_1d(np.asarray(s, float)), 0.0, self.length)
        xy = np.column_stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])])
        return xy, np.interp(s, self.s, self.heading)


def _staircase(block_x: float, block_y: float, length: float) -> np.ndarray:
    """Corners of an east / north staircase along the street grid, starting
    mid-block on the street y = 0, at least `length` long."""
    pts = [np.array([0.5 * block_x, 0.0])]
    legs = [np.array([1.5 * block_x, 0.0])]
    total = 0.0
    while True:
        step = (
            legs.pop(0) if legs else (np.array([0.0, block_y]) if len(pts) % 2 == 0 else np.array([2 * block_x, 0.0]))
        )
        pts.append(pts[-1] + step)
        total += float(np.abs(step).sum())
        if total >= length + TURN_RADIUS:
            break
    return np.array(pts)


def _round_corners(way: np.ndarray, radius: float, spacing: float = 0.1) -> Route:
    pieces = []  # dense (x, y, heading) chunks
    start = way[0]
    for i in range(1, len(way)):
        a, b = way[i - 1], way[i]
        d1 = (b - a) / np.linalg.norm(b - a)
        if i + 1 < len(way):
            d2 = (way[i + 1] - b) / np.linalg.norm(way[i + 1] - b)
            end = b - radius * d1  # tangent length of a 90-degree fillet
        else:
            d2, end = None, b
        n = max(2, int(np.ceil(np.linalg.norm(end - start) / spacing)) + 1)
        u = np.linspace(0, 1, n)[:-1]
        seg = start + u[:, None] * (end - start)
        pieces.append(np.column_stack([seg, np.full(len(seg), np.arctan2(d1[1], d1[0]))]))
        if d2 is None:
            pieces.append(np.array([[end[0], end[1], np.arctan2(d1[1], d1[0])]]))
            break
        turn = np.sign(d1[0] * d2[1] - d1[1] * d2[0])  # +1 left, -1 right
        left = np.array([-d1[1], d1[0]])
        centre = end + turn * radius * left
        a0 = np.arctan2(end[1] - centre[1], end[0] - centre[0])
        m = max(4, int(np.ceil(radius * np.pi / 2 / spacing)))
        ang = a0 + turn * np.linspace(0, np.pi / 2, m + 1)[:-1]
        arc = centre + radius * np.column_stack([np.cos(ang), np.sin(ang)])
        h0 = np.arctan2(d1[1], d1[0])
        pieces.append(np.column_stack([arc, h0 + turn * np.linspace(0, np.pi / 2, m + 1)[:-1]]))
        start = b + radius * d2
    dense = np.concatenate(pieces)
    xy = dense[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    return Route(s, xy, np.unwrap(dense[:, 2]), way)


# --------------------------------------------------------------------------- static world


@dataclass
class StaticScene:
    """All static triangles with, per triangle, class, instance id and reflectivity."""

    vertices: np.ndarray
    triangles: np.ndarray
    tri_class: np.ndarray  # uint16
    tri_instance: np.ndarray  # uint16 (persistent parked cars; 0 otherwise)
    tri_reflectivity: np.ndarray  # float32


@dataclass
class Street:
    axis: int  # 0: runs along x (constant y), 1: runs along y
    coord: float  # the constant coordinate
    lo: float  # extent along the running axis
    hi: float

    def point(self, u, lateral=0.0):
        """World xy of arc position u (from `lo`) and lateral offset (left of +axis)."""
        u = np.asarray(u, float)
        if self.axis == 0:
            return np.stack([self.lo + u, np.full_like(u, self.coord) + lateral], axis=-1)
        return np.stack([np.full_like(u, self.coord) - lateral, self.lo + u], axis=-1)

    @property
    def length(self) -> float:
        return self.hi - self.lo


@dataclass
class ParkingSlot:
    xy: np.ndarray
    heading: float
    length: float


@dataclass
class Placed:
    """An object with a fixed pose (persistent parked car)."""

    instance: int
    cls: int
    xy: np.ndarray
    heading: float
    size: np.ndarray  # l, w, h
    mesh: obj.Mesh  # local frame
    reflectivity: float


class World:
    """The town of one preset and seed. Cheap to construct (layout only);
    :meth:`static_scene` builds the triangles on first use."""

    def __init__(self, preset: Preset, seed: int = 0):
        self.preset = preset
        self.seed = int(seed)
        # Each preset is its own city: the layout seed mixes in the preset name.
        self._city = zlib.crc32(preset.name.encode())
        town = preset.town
        self.route = _round_corners(_staircase(town.block_x, town.block_y, preset.route_length), TURN_RADIUS)
        if self.route.length > preset.route_length:
            keep = self.route.s <= preset.route_length
            self.route = Route(self.route.s[keep], self.route.xy[keep], self.route.heading[keep], self.route.waypoints)
        way = self.route.waypoints
        bx, by = town.block_x, town.block_y
        self.xs = np.arange(np.floor(way[:, 0].min() / bx) - 1, np.ceil(way[:, 0].max() / bx) + 2) * bx
        self.ys = np.arange(np.floor(way[:, 1].min() / by) - 1, np.ceil(way[:, 1].max() / by) + 2) * by
        self.streets = [Street(0, y, self.xs[0], self.xs[-1]) for y in self.ys] + [
            Street(1, x, self.ys[0], self.ys[-1]) for x in self.xs
        ]
        self._static = None
        rng = seeded_rng(self.seed, self._city, 0)
        self.parking = self._parking_slots()
        self.persistent_slots, self.persistent = self._persistent_cars(rng)
        self._layout_rng_state = rng.bit_generator.state

    # ------------------------------------------------------------------ layout
    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return float(self.xs[0]), float(self.xs[-1]), float(self.ys[0]), float(self.ys[-1])

    def _parking_slots(self) -> list[ParkingSlot]:
        t = self.preset.town
        slots = []
        clear = t.road_half_width + t.sidewalk_width + 4.0  # no parking near intersections
        off = t.road_half_width - 1.1
        for st in self.streets:
            cross = self.ys if st.axis == 1 else self.xs
            for a, b in zip(cross[:-1], cross[1:]):
                u0, u1 = a - st.lo + clear, b - st.lo - clear
                n = int((u1 - u0) // self.preset.traffic.parking_slot)
                for k in range(n):
                    u = u0 + (k + 0.5) * self.preset.traffic.parking_slot
                    for side in (-1, 1):
                        xy = st.point(u, side * off)
                        # Parked with the traffic of that side (right-hand traffic).
                        if st.axis == 0:
                            heading = 0.0 if side < 0 else np.pi
                        else:
                            heading = np.pi / 2 if side < 0 else -np.pi / 2
                        slots.append(
                            ParkingSlot(np.asarray(xy, float), float(heading), self.preset.traffic.parking_slot)
                        )
        return slots

    def _persistent_cars(self, rng) -> tuple[set, list]:
        tr = self.preset.traffic
        p = tr.parking_occupancy * tr.persistent_share
        chosen = np.flatnonzero(rng.random(len(self.parking)) < p)
        cars = []
        for k, idx in enumerate(chosen):
            cars.append(_parked_car(rng, self.preset, self.parking[idx], instance=k + 1))
        return set(int(i) for i in chosen), cars

    @property
    def num_persistent(self) -> int:
        return len(self.persistent)

    # ------------------------------------------------------------------ triangles
    def static_scene(self) -> StaticScene:
        if self._static is None:
            self._static = self._build_static()
        return self._static

    def _build_static(self) -> StaticScene:
        t = self.preset.town
        rng = np.random.default_rng()
        rng.bit_generator.state = self._layout_rng_state
        parts: list[tuple[obj.Mesh, int, int, float]] = []  # mesh, class, instance, reflectivity

        def add(mesh, cls, instance=0, refl=None):
            parts.append((mesh, cls, instance, REFLECTIVITY[cls] if refl is None else refl))

        x0, x1, y0, y1 = self.bounds
        pad = 250.0
        ground = obj.Mesh(
            np.array(
                [[x0 - pad, y0 - pad, 0], [x1 + pad, y0 - pad, 0], [x1 + pad, y1 + pad, 0], [x0 - pad, y1 + pad, 0]],
                float,
            ),
            np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        )
        add(ground, ROAD)
        hw = t.road_half_width
        for i in range(len(self.xs) - 1):
            for j in range(len(self.ys) - 1):
                bx0, bx1 = self.xs[i] + hw, self.xs[i + 1] - hw
                by0, by1 = self.ys[j] + hw, self.ys[j + 1] - hw
                self._block(rng, add, bx0, bx1, by0, by1)
        for car in self.persistent:
            add(obj.transform(car.mesh, car.xy[0], car.xy[1], car.heading), CAR, car.instance, car.reflectivity)
        meshes = [p[0] for p in parts]
        merged = obj.merge(meshes)
        counts = [m.num_triangles for m in meshes]
        return StaticScene(
            merged.vertices,
            merged.triangles,
            np.repeat([p[1] for p in parts], counts).astype(np.uint16),
            np.repeat([p[2] for p in parts], counts).astype(np.uint16),
            np.repeat([p[3] for p in parts], counts).astype(np.float32),
        )

    def _block(self, rng, add, bx0, bx1, by0, by1):
        t = self.preset.town
        sw = t.sidewalk_width
        h = CURB_HEIGHT
        # Sidewalk ring and the block interior, raised by the curb height.
        add(obj.cuboid(bx0, bx1, by0, by0 + sw, 0, h), SIDEWALK)
        add(obj.cuboid(bx0, bx1, by1 - sw, by1, 0, h), SIDEWALK)
        add(obj.cuboid(bx0, bx0 + sw, by0 + sw, by1 - sw, 0, h), SIDEWALK)
        add(obj.cuboid(bx1 - sw, bx1, by0 + sw, by1 - sw, 0, h), SIDEWALK)
        add(obj.cuboid(bx0 + sw, bx1 - sw, by0 + sw, by1 - sw, 0, h), TERRAIN)
        depth_max = min(t.building_depth[1], (by1 - by0) / 2 - sw - t.setback[1] - 1.0)
        # Four sides: (start, direction along the side, inward normal, length).
        sides = [
            (np.array([bx0, by0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), bx1 - bx0),
            (np.array([bx1, by1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), bx1 - bx0),
            (np.array([bx0, by1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), by1 - by0),
            (np.array([bx1, by0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), by1 - by0),
        ]
        for k, (p0, d, n, length) in enumerate(sides):
            # x-sides run the full block; y-sides stop where the x-side rows begin.
            margin = 0.0 if k < 2 else sw + t.setback[1] + depth_max
            self._building_row(rng, add, p0, d, n, length, margin, depth_max)
            self._sidewalk_furniture(rng, add, p0, d, n, length)

    def _building_row(self, rng, add, p0, d, n, length, margin, depth_max):
        t = self.preset.town
        sw = t.sidewalk_width
        u = margin + rng.uniform(0, 3.0)
        end = length - margin
        heading = np.arctan2(d[1], d[0])
        while u < end - 4.0:
            width = min(rng.uniform(*t.building_width), end - u)
            depth = rng.uniform(t.building_depth[0], max(t.building_depth[0], depth_max))
            depth = min(depth, max(depth_max, 4.0))
            setback = rng.uniform(*t.setback)
            height = rng.uniform(*t.building_height)
            front = sw + setback
            c = p0 + d * (u + width / 2) + n * (front + depth / 2)
            add(
                obj.oriented_cuboid(c[0], c[1], heading, width, depth, 0.0, height),
                BUILDING,
                refl=REFLECTIVITY[BUILDING] * rng.uniform(0.7, 1.3),
            )
            if rng.random() < 0.35 and height > 7:  # stepped upper floors
                inset = rng.uniform(1.0, 3.0)
                c2 = c + n * inset / 2
                add(
                    obj.oriented_cuboid(
                        c2[0],
                        c2[1],
                        heading,
                        max(width - 2 * inset, 2.0),
                        max(depth - inset, 2.0),
                        height,
                        height + rng.uniform(2.5, 6.0),
                    ),
                    BUILDING,
                )
            if rng.random() < 0.2 and setback < 1.5 and width > 6:  # awning / porch roof over the sidewalk
                ca = p0 + d * (u + width / 2) + n * (front - 0.8)
                add(obj.oriented_cuboid(ca[0], ca[1], heading, width * 0.6, 1.6, 2.8, 3.0), BUILDING)
            if rng.random() < 0.5 and setback > 1.5:  # bushes in the front yard
                for _ in range(rng.integers(1, 4)):
                    cb = p0 + d * (u + rng.uniform(0.5, width - 0.5)) + n * (sw + rng.uniform(0.6, setback - 0.3))
                    add(obj.bush_mesh(rng, cb[0], cb[1], CURB_HEIGHT), VEGETATION)
            u += width
            if rng.random() < t.gap_probability:
                gap = rng.uniform(*t.building_gap)
                if rng.random() < t.wall_probability and u + gap < end:
                    cw = p0 + d * (u + gap / 2) + n * (front + 0.15)
                    add(obj.oriented_cuboid(cw[0], cw[1], heading, gap, 0.3, 0.0, rng.uniform(1.0, 2.4)), WALL)
                u += gap

    def _sidewalk_furniture(self, rng, add, p0, d, n, length):
        t = self.preset.town
        sw = t.sidewalk_width
        z = CURB_HEIGHT
        taken = []

        def free(u, clearance=2.0):
            return all(abs(u - v) > clearance for v in taken)

        def along(spacing, first):
            u = first
            while spacing > 0 and u < length - 3.0:
                yield u
                u += spacing * rng.uniform(0.7, 1.3)

        for u in along(t.pole_spacing, rng.uniform(3.0, 3.0 + t.pole_spacing)):
            p = p0 + d * u + n * 0.5
            add(obj.street_light_mesh(p[0], p[1], z, -n, rng.uniform(6.0, 8.5)), POLE)
            taken.append(u)
        for u in along(t.sign_spacing, rng.uniform(5.0, 5.0 + t.sign_spacing)):
            if free(u):
                p = p0 + d * u + n * 0.4
                add(obj.sign_mesh(p[0], p[1], z, np.arctan2(d[1], d[0])), POLE)
                taken.append(u)
        for u in along(t.tree_spacing, rng.uniform(4.0, 4.0 + max(t.tree_spacing, 1.0))):
            if free(u, 3.0) and rng.random() < 0.85:
                p = p0 + d * u + n * 0.8  # tree pits by the curb, clear of the walkway
                add(obj.tree_mesh(rng, p[0], p[1], z, scale=rng.uniform(0.8, 1.2)), VEGETATION)
                taken.append(u)
        for u in along(t.bush_spacing, rng.uniform(2.0, 2.0 + max(t.bush_spacing, 1.0))):
            if free(u, 1.5) and rng.random() < 0.6:
                p = p0 + d * u + n * (sw + 0.6)  # just behind the sidewalk, in front of the buildings
                add(obj.bush_mesh(rng, p[0], p[1], z), VEGETATION)

    # ------------------------------------------------------------------ traversals
    def traversal(self, t: int) -> TraversalPlan:
        return TraversalPlan(self, int(t))


def _parked_car(rng, preset: Preset, slot: ParkingSlot, instance: int) -> Placed:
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


# --------------------------------------------------------------------------- road users per traversal

# Motion kinds.
STATIC, WRAP, PINGPONG, FOLLOW = 0, 1, 2, 3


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
class ObjectState:
    """Where the road users are at one instant."""

    index: np.ndarray  # rows of Movers
    xy: np.ndarray  # (k, 2)
    heading: np.ndarray  # (k,)


class TraversalPlan:
    """One drive along the route: ego poses at the scan times and the road users."""

    def __init__(self, world: World, t: int):
        self.world = world
        self.index = t
        p = world.preset
        rng = seeded_rng(world.seed, world._city, 1, t)
        self.speed = float(rng.uniform(*p.ego_speed))
        self.lateral = float(np.clip(rng.normal(0, p.lateral_std), -2 * p.lateral_std, 2 * p.lateral_std))
        spacing = self.speed * p.scan_interval
        s0 = float(rng.uniform(0, spacing))
        n = int(np.floor((world.route.length - s0) / spacing)) + 1
        if n < 1:
            raise ValueError("the route is shorter than one scan spacing")
        self.times = np.arange(n) * p.scan_interval
        self.s = s0 + self.speed * self.times
        # Small, smooth wander inside the lane and sensor attitude noise.
        wander = 0.12 * np.sin(self.s / rng.uniform(25, 60) + rng.uniform(0, 2 * np.pi))
        xy, heading = world.route.at(self.s)
        self.heading = heading + rng.normal(0, 0.004, n)
        left = np.column_stack([-np.sin(heading), np.cos(heading)])
        self.xy = xy + left * (-LANE_OFFSET + self.lateral + wander)[:, None]
        self.pitch = rng.normal(0, 0.003, n)
        self.roll = rng.normal(0, 0.003, n)
        self.azimuth_phase = rng.uniform(0, 2 * np.pi, n)
        self.movers = self._movers(rng)

    def __len__(self) -> int:
        return len(self.times)

    def pose(self, k: int) -> np.ndarray:
        """4x4 sensor-to-world pose of scan k."""
        cy, sy = np.cos(self.heading[k]), np.sin(self.heading[k])
        cp, sp = np.cos(self.pitch[k]), np.sin(self.pitch[k])
        cr, sr = np.cos(self.roll[k]), np.sin(self.roll[k])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        pose = np.eye(4)
        pose[:3, :3] = rz @ ry @ rx
        pose[:3, 3] = [self.xy[k, 0], self.xy[k, 1], self.world.preset.lidar.height]
        return pose

    # ------------------------------------------------------------------ population
    def _movers(self, rng) -> Movers:
        w, p = self.world, self.world.preset
        town, tr = p.town, p.traffic
        rows = []  # dicts

        def add(
            cls,
            kind,
            origin,
            direction,
            length,
            speed,
            u0,
            size,
            mesh,
            priority,
            category,
            lateral=0.0,
            refl=None,
            base=0.0,
        ):
            rows.append(
                dict(
                    cls=cls,
                    kind=kind,
                    origin=origin,
                    direction=direction,
                    length=length,
                    speed=speed,
                    u0=u0,
                    lateral=lateral,
                    size=size,
                    mesh=mesh,
                    priority=priority,
                    category=category,
                    refl=REFLECTIVITY[cls] if refl is None else refl,
                    base=base,
                )
            )

        def car():
            mesh, dims = obj.car_mesh(p.car.sample(rng), rng)
            return mesh, dims

        # Cars following the route in the ego's lane, at the ego's speed.
        offsets = []
        u = 12.0 + rng.exponential(tr.car_gap)
        while u < w.route.length:
            offsets.append(u)
            u += 9.0 + rng.exponential(tr.car_gap)
        u = -(12.0 + rng.exponential(tr.car_gap))
        while u > -w.route.length:
            offsets.append(u)
            u -= 9.0 + rng.exponential(tr.car_gap)
        for off in offsets:
            mesh, dims = car()
            add(
                CAR,
                FOLLOW,
                np.zeros(2),
                np.zeros(2),
                0.0,
                self.speed,
                off,
                dims,
                mesh,
                1,
                "moving",
                lateral=-LANE_OFFSET + rng.normal(0, 0.1),
                refl=rng.uniform(0.05, 0.6),
            )

        ego_lanes = _route_lanes(w)
        for si, st in enumerate(w.streets):
            for sign in (1, -1):
                direction = np.array([1.0, 0.0]) if st.axis == 0 else np.array([0.0, 1.0])
                direction = direction * sign
                right = np.array([direction[1], -direction[0]])
                along_origin = st.point(0.0) if sign > 0 else st.point(st.length)
                # Moving cars (not in the ego's own lane, which FOLLOW cars fill).
                if (si, sign) not in ego_lanes:
                    speed = rng.uniform(*tr.car_speed)
                    u = rng.uniform(0, tr.car_gap)
                    while u < st.length:
                        mesh, dims = car()
                        add(
                            CAR,
                            WRAP,
                            along_origin + right * (LANE_OFFSET + rng.normal(0, 0.1)),
                            direction,
                            st.length,
                            speed,
                            u,
                            dims,
                            mesh,
                            4,
                            "moving",
                            refl=rng.uniform(0.05, 0.6),
                        )
                        u += dims[0] + 5.0 + rng.exponential(tr.car_gap)
                # Cyclists in the bike lane, one speed per lane.
                n_cyc = rng.poisson(tr.cyclists_per_km * st.length / 1000)
                speed = rng.uniform(*tr.cyclist_speed)
                us = np.sort(rng.uniform(0, st.length, n_cyc))
                last = -np.inf
                for u in us:
                    if u - last < 4.0:
                        continue
                    last = u
                    mesh, dims = obj.cyclist_mesh(p.cyclist.sample(rng), rng)
                    off = town.road_half_width - 2.9 + rng.normal(0, 0.1)
                    add(
                        CYCLIST,
                        WRAP,
                        along_origin + right * off,
                        direction,
                        st.length,
                        speed,
                        u,
                        dims,
                        mesh,
                        3,
                        "moving",
                    )

        # Parked cars in the free slots.
        tr_occ = (
            tr.parking_occupancy * (1 - tr.persistent_share) / max(1e-9, 1 - tr.parking_occupancy * tr.persistent_share)
        )
        for k, slot in enumerate(w.parking):
            if k in w.persistent_slots or rng.random() >= tr_occ:
                continue
            pc = _parked_car(rng, p, slot, 0)
            add(
                CAR,
                STATIC,
                pc.xy,
                np.array([np.cos(pc.heading), np.sin(pc.heading)]),
                0.0,
                0.0,
                0.0,
                pc.size,
                pc.mesh,
                0,
                "parked",
                refl=pc.reflectivity,
            )

        # Pedestrians on the sidewalks (walking back and forth, or standing).
        hw, sw = town.road_half_width, town.sidewalk_width
        for i in range(len(w.xs) - 1):
            for j in range(len(w.ys) - 1):
                bx0, bx1 = w.xs[i] + hw, w.xs[i + 1] - hw
                by0, by1 = w.ys[j] + hw, w.ys[j + 1] - hw
                for start, d, n, length in (
                    (np.array([bx0, by0]), np.array([1.0, 0]), np.array([0, 1.0]), bx1 - bx0),
                    (np.array([bx1, by1]), np.array([-1.0, 0]), np.array([0, -1.0]), bx1 - bx0),
                    (np.array([bx0, by1]), np.array([0, -1.0]), np.array([1.0, 0]), by1 - by0),
                    (np.array([bx1, by0]), np.array([0, 1.0]), np.array([-1.0, 0]), by1 - by0),
                ):
                    for _ in range(rng.poisson(tr.pedestrians_per_100m * length / 100)):
                        lat = rng.uniform(1.5, max(1.6, sw - 0.5))  # the walkway, clear of poles and trees
                        standing = rng.random() < tr.standing_share
                        mesh, dims = obj.pedestrian_mesh(p.pedestrian.sample(rng), rng, walking=not standing)
                        u = rng.uniform(2.0, length - 2.0)
                        if standing:
                            ang = rng.uniform(0, 2 * np.pi)
                            add(
                                PEDESTRIAN,
                                STATIC,
                                start + d * u + n * lat,
                                np.array([np.cos(ang), np.sin(ang)]),
                                0.0,
                                0.0,
                                0.0,
                                dims,
                                mesh,
                                2,
                                "standing",
                                base=CURB_HEIGHT,
                            )
                        else:
                            add(
                                PEDESTRIAN,
                                PINGPONG,
                                start + d * 2.0 + n * lat,
                                d,
                                length - 4.0,
                                rng.uniform(0.8, 1.6),
                                u - 2.0,
                                dims,
                                mesh,
                                2,
                                "walking",
                                base=CURB_HEIGHT,
                            )
        # Pedestrians crossing at intersections (back and forth over the crosswalk).
        for x in w.xs:
            for y in w.ys:
                for d in (np.array([1.0, 0]), np.array([0, 1.0])):
                    for side in (-1, 1):
                        for _ in range(rng.poisson(tr.crossing_pedestrians / 2)):
                            # Crosswalk across the street running along `d`, beside the junction.
                            across = np.array([-d[1], d[0]])
                            c = np.array([x, y]) + d * side * (hw + 2.0 + rng.uniform(-0.6, 0.6))
                            mesh, dims = obj.pedestrian_mesh(p.pedestrian.sample(rng), rng)
                            length = 2 * hw - 0.8  # curb to curb, on the road surface
                            add(
                                PEDESTRIAN,
                                PINGPONG,
                                c - across * length / 2,
                                across,
                                length,
                                rng.uniform(1.0, 1.6),
                                rng.uniform(0, 2 * length),
                                dims,
                                mesh,
                                2,
                                "crossing",
                            )

        first_id = w.num_persistent + 1
        if len(rows) + first_id > MAX_OBJECTS_PER_TRAVERSAL:
            raise ValueError(
                f"the world has too many road users per traversal ({len(rows)}) for 16-bit instance ids; "
                "use a shorter route"
            )
        k = len(rows)
        return Movers(
            instance=np.arange(first_id, first_id + k, dtype=np.uint16),
            cls=np.array([r["cls"] for r in rows], np.uint16),
            kind=np.array([r["kind"] for r in rows], np.int8),
            origin=np.array([r["origin"] for r in rows], float).reshape(k, 2),
            direction=np.array([r["direction"] for r in rows], float).reshape(k, 2),
            length=np.array([r["length"] for r in rows], float),
            speed=np.array([r["speed"] for r in rows], float),
            u0=np.array([r["u0"] for r in rows], float),
            lateral=np.array([r["lateral"] for r in rows], float),
            size=np.array([r["size"] for r in rows], float).reshape(k, 3),
            reflectivity=np.array([r["refl"] for r in rows], float),
            priority=np.array([r["priority"] for r in rows], np.int8),
            base=np.array([r["base"] for r in rows], float),
            meshes=[r["mesh"] for r in rows],
            category=[r["category"] for r in rows],
        )

    # ------------------------------------------------------------------ motion
    def objects_at(self, k: int, radius: float) -> ObjectState:
        """Road users present at scan k within `radius` of the sensor, with
        overlapping ones removed (the ego first, then by priority)."""
        m = self.movers
        tau = self.times[k]
        xy = np.zeros((len(m.kind), 2))
        heading = np.arctan2(m.direction[:, 1], m.direction[:, 0])
        present = np.ones(len(m.kind), bool)

        st = m.kind == STATIC
        xy[st] = m.origin[st]

        wr = m.kind == WRAP
        u = np.mod(m.u0[wr] + m.speed[wr] * tau, m.length[wr])
        xy[wr] = m.origin[wr] + m.direction[wr] * u[:, None]

        pp = m.kind == PINGPONG
        period = 2 * m.length[pp]
        u = np.mod(m.u0[pp] + m.speed[pp] * tau, period)
        back = u > m.length[pp]
        u = np.where(back, period - u, u)
        xy[pp] = m.origin[pp] + m.direction[pp] * u[:, None]
        heading[pp] = np.where(back, heading[pp] + np.pi, heading[pp])

        fo = m.kind == FOLLOW
        s = self.s[k] + m.u0[fo]
        inside = (s >= 0) & (s <= self.world.route.length)
        pos, hd = self.world.route.at(s)
        left = np.column_stack([-np.sin(hd), np.cos(hd)])
        xy[fo] = pos + left * m.lateral[fo][:, None]
        heading[fo] = hd
        present[np.flatnonzero(fo)[~inside]] = False

        near = present & (np.linalg.norm(xy - self.xy[k], axis=1) < radius + np.linalg.norm(m.size[:, :2], axis=1))
        idx = np.flatnonzero(near)
        idx = idx[np.lexsort((idx, m.priority[idx]))]
        keep = _non_overlapping(xy[idx], heading[idx], m.size[idx, :2], self.xy[k], self.heading[k])
        idx = np.sort(idx[keep])
        return ObjectState(idx, xy[idx], _wrap(heading[idx]))


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _route_lanes(world: World) -> set:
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


def _footprint(xy, heading, lw):
    """(4, 2) footprint of a road user: its box's bottom corners seen from above."""
    box = np.array([[xy[0], xy[1], 0.0, lw[0], lw[1], 1.0, heading]])
    return box_corners(box)[0, :4, :2]


def _overlap(a, b) -> bool:
    """Separating-axis test of two convex quads (4, 2)."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-e[1], e[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _non_overlapping(xy, heading, lw, ego_xy, ego_heading, margin: float = 0.3) -> np.ndarray:
    """Greedy: keep an object unless its footprint (grown by `margin`)
    overlaps the ego's or one already kept. Input is in priority order."""
    n = len(xy)
    keep = np.zeros(n, bool)
    if n == 0:
        return keep
    grown = lw + margin
    radius = np.linalg.norm(grown, axis=1) / 2
    ego = _footprint(ego_xy, ego_heading, np.array(EGO_SIZE) + margin)
    ego_r = np.linalg.norm(np.array(EGO_SIZE) + margin) / 2
    kept_quads, kept_xy, kept_r = [], [], []
    for i in range(n):
        quad = None
        if np.linalg.norm(xy[i] - ego_xy) < radius[i] + ego_r:
            quad = _footprint(xy[i], heading[i], grown[i])
            if _overlap(quad, ego):
                continue
        clash = False
        if kept_xy:
            d = np.linalg.norm(np.array(kept_xy) - xy[i], axis=1)
            for j in np.flatnonzero(d < radius[i] + np.array(kept_r)):
                quad = _footprint(xy[i], heading[i], grown[i]) if quad is None else quad
                if _overlap(quad, kept_quads[j]):
                    clash = True
                    break
        if clash:
            continue
        keep[i] = True
        kept_quads.append(_footprint(xy[i], heading[i], grown[i]) if quad is None else quad)
        kept_xy.append(xy[i])
        kept_r.append(radius[i])
    return keep
