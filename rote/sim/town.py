"""The static town: a grid of streets (two lanes, a bike lane and a parking
strip on each side, curbs) with blocks between them: raised sidewalks,
building rows with gaps, walls closing some gaps, street lights, traffic
signs, trees and bushes. All of it is seeded and identical in every
traversal; :func:`build_static_scene` turns it into triangles.

Also the simulator's point classes, their reflectivity and its seeding.

Coordinates: world x east, y north, z up; the road surface is z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rote.data.kitti import PointClass as PC
from rote.sim import objects as obj
from rote.sim.presets import TownSpec

__all__ = [
    "BUILDING",
    "CAR",
    "CLASS_NAMES",
    "CURB_HEIGHT",
    "CYCLIST",
    "LANE_OFFSET",
    "PEDESTRIAN",
    "POLE",
    "REFLECTIVITY",
    "ROAD",
    "SIDEWALK",
    "TERRAIN",
    "VEGETATION",
    "WALL",
    "ParkingSlot",
    "Placed",
    "StaticScene",
    "Street",
    "build_static_scene",
    "seeded_rng",
]

# Point classes, as plain ints for the label arrays (rote.data.PointClass).
ROAD, SIDEWALK, BUILDING, WALL, POLE, VEGETATION, TERRAIN = (
    int(c) for c in (PC.ROAD, PC.SIDEWALK, PC.BUILDING, PC.WALL, PC.POLE, PC.VEGETATION, PC.TERRAIN)
)
CAR, PEDESTRIAN, CYCLIST = int(PC.CAR), int(PC.PEDESTRIAN), int(PC.CYCLIST)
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


def seeded_rng(seed: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *[int(k) for k in keys]]))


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


# --------------------------------------------------------------------------- layout


def street_grid(waypoints: np.ndarray, town: TownSpec) -> tuple[np.ndarray, np.ndarray, list[Street]]:
    """Street centre lines x = xs and y = ys around the route's corners
    (a block more on every side) and the streets along them."""
    bx, by = town.block_x, town.block_y
    xs = np.arange(np.floor(waypoints[:, 0].min() / bx) - 1, np.ceil(waypoints[:, 0].max() / bx) + 2) * bx
    ys = np.arange(np.floor(waypoints[:, 1].min() / by) - 1, np.ceil(waypoints[:, 1].max() / by) + 2) * by
    streets = [Street(0, y, xs[0], xs[-1]) for y in ys] + [Street(1, x, ys[0], ys[-1]) for x in xs]
    return xs, ys, streets


def parking_slots(streets, xs, ys, town: TownSpec, slot_length: float) -> list[ParkingSlot]:
    """Slots along both curbs of every street, none near an intersection."""
    slots = []
    clear = town.road_half_width + town.sidewalk_width + 4.0  # no parking near intersections
    off = town.road_half_width - 1.1
    for st in streets:
        cross = ys if st.axis == 1 else xs
        for a, b in zip(cross[:-1], cross[1:]):
            u0, u1 = a - st.lo + clear, b - st.lo - clear
            n = int((u1 - u0) // slot_length)
            for k in range(n):
                u = u0 + (k + 0.5) * slot_length
                for side in (-1, 1):
                    xy = st.point(u, side * off)
                    # Parked with the traffic of that side (right-hand traffic).
                    if st.axis == 0:
                        heading = 0.0 if side < 0 else np.pi
                    else:
                        heading = np.pi / 2 if side < 0 else -np.pi / 2
                    slots.append(ParkingSlot(np.asarray(xy, float), float(heading), slot_length))
    return slots


def block_bounds(xs, ys, road_half_width: float):
    """(x0, x1, y0, y1) of each block between the streets, curb to curb."""
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            bx0, bx1 = xs[i] + road_half_width, xs[i + 1] - road_half_width
            by0, by1 = ys[j] + road_half_width, ys[j + 1] - road_half_width
            yield bx0, bx1, by0, by1


def block_sides(bx0, bx1, by0, by1) -> list:
    """A block's four sides: (start, direction along the side, inward normal, length)."""
    return [
        (np.array([bx0, by0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), bx1 - bx0),
        (np.array([bx1, by1]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), bx1 - bx0),
        (np.array([bx0, by1]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), by1 - by0),
        (np.array([bx1, by0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), by1 - by0),
    ]


# --------------------------------------------------------------------------- triangles


class _SceneParts:
    """Meshes with their class, instance id and reflectivity, merged at the end."""

    def __init__(self):
        self.parts: list[tuple[obj.Mesh, int, int, float]] = []

    def add(self, mesh, cls, instance=0, refl=None):
        self.parts.append((mesh, cls, instance, REFLECTIVITY[cls] if refl is None else refl))

    def scene(self) -> StaticScene:
        meshes = [p[0] for p in self.parts]
        merged = obj.merge(meshes)
        counts = [m.num_triangles for m in meshes]
        return StaticScene(
            merged.vertices,
            merged.triangles,
            np.repeat([p[1] for p in self.parts], counts).astype(np.uint16),
            np.repeat([p[2] for p in self.parts], counts).astype(np.uint16),
            np.repeat([p[3] for p in self.parts], counts).astype(np.float32),
        )


def build_static_scene(rng, town: TownSpec, xs, ys, placed) -> StaticScene:
    """The ground, every block of the grid `xs` x `ys` (drawn from `rng`) and
    the `placed` objects (persistent parked cars) as triangles."""
    parts = _SceneParts()
    x0, x1, y0, y1 = float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1])
    pad = 250.0
    ground = obj.Mesh(
        np.array(
            [[x0 - pad, y0 - pad, 0], [x1 + pad, y0 - pad, 0], [x1 + pad, y1 + pad, 0], [x0 - pad, y1 + pad, 0]],
            float,
        ),
        np.array([[0, 1, 2], [0, 2, 3]], np.int32),
    )
    parts.add(ground, ROAD)
    for bx0, bx1, by0, by1 in block_bounds(xs, ys, town.road_half_width):
        _block(rng, parts.add, town, bx0, bx1, by0, by1)
    for car in placed:
        parts.add(obj.transform(car.mesh, car.xy[0], car.xy[1], car.heading), car.cls, car.instance, car.reflectivity)
    return parts.scene()


def _block(rng, add, town: TownSpec, bx0, bx1, by0, by1):
    sw = town.sidewalk_width
    h = CURB_HEIGHT
    # Sidewalk ring and the block interior, raised by the curb height.
    add(obj.cuboid(bx0, bx1, by0, by0 + sw, 0, h), SIDEWALK)
    add(obj.cuboid(bx0, bx1, by1 - sw, by1, 0, h), SIDEWALK)
    add(obj.cuboid(bx0, bx0 + sw, by0 + sw, by1 - sw, 0, h), SIDEWALK)
    add(obj.cuboid(bx1 - sw, bx1, by0 + sw, by1 - sw, 0, h), SIDEWALK)
    add(obj.cuboid(bx0 + sw, bx1 - sw, by0 + sw, by1 - sw, 0, h), TERRAIN)
    depth_max = min(town.building_depth[1], (by1 - by0) / 2 - sw - town.setback[1] - 1.0)
    for k, (p0, d, n, length) in enumerate(block_sides(bx0, bx1, by0, by1)):
        # x-sides run the full block; y-sides stop where the x-side rows begin.
        margin = 0.0 if k < 2 else sw + town.setback[1] + depth_max
        _building_row(rng, add, town, p0, d, n, length, margin, depth_max)
        _sidewalk_furniture(rng, add, town, p0, d, n, length)


def _building_row(rng, add, town: TownSpec, p0, d, n, length, margin, depth_max):
    """Buildings along one side of a block, from `p0` along `d`, fronts facing
    the street (`n` points into the block), with gaps and walls between them."""
    sw = town.sidewalk_width
    u = margin + rng.uniform(0, 3.0)
    end = length - margin
    heading = np.arctan2(d[1], d[0])
    while u < end - 4.0:
        width = min(rng.uniform(*town.building_width), end - u)
        depth = rng.uniform(town.building_depth[0], max(town.building_depth[0], depth_max))
        depth = min(depth, max(depth_max, 4.0))
        setback = rng.uniform(*town.setback)
        height = rng.uniform(*town.building_height)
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
        if rng.random() < town.gap_probability:
            gap = rng.uniform(*town.building_gap)
            if rng.random() < town.wall_probability and u + gap < end:
                cw = p0 + d * (u + gap / 2) + n * (front + 0.15)
                add(obj.oriented_cuboid(cw[0], cw[1], heading, gap, 0.3, 0.0, rng.uniform(1.0, 2.4)), WALL)
            u += gap


def _sidewalk_furniture(rng, add, town: TownSpec, p0, d, n, length):
    """Street lights, signs, trees and bushes along one side of a block, kept apart."""
    sw = town.sidewalk_width
    z = CURB_HEIGHT
    taken = []

    def free(u, clearance=2.0):
        return all(abs(u - v) > clearance for v in taken)

    def along(spacing, first):
        u = first
        while spacing > 0 and u < length - 3.0:
            yield u
            u += spacing * rng.uniform(0.7, 1.3)

    for u in along(town.pole_spacing, rng.uniform(3.0, 3.0 + town.pole_spacing)):
        p = p0 + d * u + n * 0.5
        add(obj.street_light_mesh(p[0], p[1], z, -n, rng.uniform(6.0, 8.5)), POLE)
        taken.append(u)
    for u in along(town.sign_spacing, rng.uniform(5.0, 5.0 + town.sign_spacing)):
        if free(u):
            p = p0 + d * u + n * 0.4
            add(obj.sign_mesh(p[0], p[1], z, np.arctan2(d[1], d[0])), POLE)
            taken.append(u)
    for u in along(town.tree_spacing, rng.uniform(4.0, 4.0 + max(town.tree_spacing, 1.0))):
        if free(u, 3.0) and rng.random() < 0.85:
            p = p0 + d * u + n * 0.8  # tree pits by the curb, clear of the walkway
            add(obj.tree_mesh(rng, p[0], p[1], z, scale=rng.uniform(0.8, 1.2)), VEGETATION)
            taken.append(u)
    for u in along(town.bush_spacing, rng.uniform(2.0, 2.0 + max(town.bush_spacing, 1.0))):
        if free(u, 1.5) and rng.random() < 0.6:
            p = p0 + d * u + n * (sw + 0.6)  # just behind the sidewalk, in front of the buildings
            add(obj.bush_mesh(rng, p[0], p[1], z), VEGETATION)
