"""Triangle meshes of the things in the simulated world.

Every mesh is a pair (vertices float64 (V, 3), triangles int32 (F, 3)).
Object meshes (cars, pedestrians, cyclists) are built in the object's own
frame: x forward, y left, z up, the origin at the centre of the box's
bottom face; the box of the label is the tight bounding box of the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Corner order of a hexahedron: bottom face (z0) counter-clockwise seen from
# above, then the top face in the same order.
_HEX_FACES = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],  # bottom
        [4, 5, 6],
        [4, 6, 7],  # top
        [0, 1, 5],
        [0, 5, 4],  # side y-
        [1, 2, 6],
        [1, 6, 5],  # side x+
        [2, 3, 7],
        [2, 7, 6],  # side y+
        [3, 0, 4],
        [3, 4, 7],  # side x-
    ],
    dtype=np.int32,
)


@dataclass
class Mesh:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (F, 3) int32

    @property
    def num_triangles(self) -> int:
        return len(self.triangles)


def merge(meshes) -> Mesh:
    meshes = list(meshes)
    if not meshes:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32))
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.triangles + o for m, o in zip(meshes, offsets)]).astype(np.int32),
    )


def hexahedron(bottom, top, z0: float, z1: float) -> Mesh:
    """A six-faced solid between two horizontal quads (each (4, 2), counter-clockwise)."""
    b, t = np.asarray(bottom, float), np.asarray(top, float)
    v = np.vstack([np.column_stack([b, np.full(4, z0)]), np.column_stack([t, np.full(4, z1)])])
    return Mesh(v, _HEX_FACES.copy())


def _rect(x0, x1, y0, y1):
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def cuboid(x0, x1, y0, y1, z0, z1) -> Mesh:
    r = _rect(x0, x1, y0, y1)
    return hexahedron(r, r, z0, z1)


def frustum(bx: tuple, by: tuple, tx: tuple, ty: tuple, z0: float, z1: float) -> Mesh:
    """Bottom rectangle bx x by at z0, top rectangle tx x ty at z1 (e.g. a car cabin)."""
    return hexahedron(_rect(*bx, *by), _rect(*tx, *ty), z0, z1)


def oriented_cuboid(cx, cy, heading, length, width, z0, z1) -> Mesh:
    """A box footprint rotated by `heading` about its centre (cx, cy)."""
    m = cuboid(-length / 2, length / 2, -width / 2, width / 2, z0, z1)
    return transform(m, cx, cy, heading)


def transform(mesh: Mesh, x: float, y: float, heading: float, z: float = 0.0) -> Mesh:
    c, s = np.cos(heading), np.sin(heading)
    v = mesh.vertices
    out = np.empty_like(v)
    out[:, 0] = c * v[:, 0] - s * v[:, 1] + x
    out[:, 1] = s * v[:, 0] + c * v[:, 1] + y
    out[:, 2] = v[:, 2] + z
    return Mesh(out, mesh.triangles)


_ICO = None


def _icosphere_unit() -> Mesh:
    """Unit icosphere, one subdivision (42 vertices, 80 triangles)."""
    global _ICO
    if _ICO is None:
        p = (1 + 5**0.5) / 2
        v = np.array(
            [
                [-1, p, 0],
                [1, p, 0],
                [-1, -p, 0],
                [1, -p, 0],
                [0, -1, p],
                [0, 1, p],
                [0, -1, -p],
                [0, 1, -p],
                [p, 0, -1],
                [p, 0, 1],
                [-p, 0, -1],
                [-p, 0, 1],
            ],
            float,
        )
        f = [
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ]
        verts = list(v / np.linalg.norm(v, axis=1, keepdims=True))
        mid = {}

        def midpoint(a, b):
            key = (min(a, b), max(a, b))
            if key not in mid:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                mid[key] = len(verts) - 1
            return mid[key]

        faces = []
        for a, b, c in f:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        _ICO = Mesh(np.array(verts), np.array(faces, np.int32))
    return _ICO


def blob(rng: np.random.Generator, centre, radii, roughness: float = 0.15) -> Mesh:
    """An irregular ellipsoid (tree crown, bush): an icosphere with jittered radii."""
    unit = _icosphere_unit()
    scale = 1.0 + roughness * rng.uniform(-1, 1, len(unit.vertices))
    v = unit.vertices * scale[:, None] * np.asarray(radii, float) + np.asarray(centre, float)
    return Mesh(v, unit.triangles.copy())


# --------------------------------------------------------------------------- road users


def _recentre(parts, size) -> tuple[Mesh, np.ndarray]:
    """Merge parts, centre the footprint on the origin; return (mesh, box size).

    The box is the requested size (as an annotator's box, it may be a little
    looser than the shape), grown where the shape sticks out."""
    m = merge(parts)
    lo, hi = m.vertices.min(axis=0), m.vertices.max(axis=0)
    v = m.vertices.copy()
    v[:, 0] -= (lo[0] + hi[0]) / 2
    v[:, 1] -= (lo[1] + hi[1]) / 2
    v[:, 2] -= lo[2]
    return Mesh(v, m.triangles), np.maximum(np.asarray(size, float), hi - lo)


def car_mesh(size, rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    """Body on four wheels plus a cabin (glasshouse), fitted to a box l x w x h.

    Taller cars (SUVs, vans) get longer cabins and a higher belt line."""
    l, w, h = (float(v) for v in size)
    wheel = min(0.68, 0.42 * h)
    tall = np.clip((h / l - 0.33) / 0.15, 0.0, 1.0)  # 0 sedan ... 1 van-like
    belt = h * rng.uniform(0.52, 0.58) + 0.05 * tall * h
    wx = l / 2 - 0.8 * wheel
    wy = w / 2 - 0.13
    parts = [
        cuboid(sx * wx - wheel / 2, sx * wx + wheel / 2, sy * wy - 0.12, sy * wy + 0.12, 0.0, wheel)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    # Body: from above the wheel hubs to the belt line, hood and boot chamfered.
    z0 = 0.45 * wheel
    chamfer = l * rng.uniform(0.04, 0.08)
    parts.append(
        frustum(
            (-l / 2, l / 2),
            (-w / 2, w / 2),
            (-l / 2 + 0.5 * chamfer, l / 2 - chamfer),
            (-w / 2 + 0.04, w / 2 - 0.04),
            z0,
            belt,
        )
    )
    # Cabin: shifted back, narrower at the roof.
    cab = l * (rng.uniform(0.42, 0.52) + 0.3 * tall)
    cab = min(cab, 0.9 * l)
    back = -l / 2 + l * rng.uniform(0.06, 0.12) * (1 - tall) + 0.02
    front = back + cab
    roof_front = front - (h - belt) * (1.4 - 0.9 * tall)
    roof_back = back + (h - belt) * (0.5 - 0.4 * tall)
    parts.append(
        frustum(
            (back, front),
            (-w / 2 + 0.08, w / 2 - 0.08),
            (roof_back, max(roof_front, roof_back + 0.3)),
            (-w / 2 + 0.2, w / 2 - 0.2),
            belt,
            h,
        )
    )
    return _recentre(parts, size)


def pedestrian_mesh(size, rng: np.random.Generator, walking: bool = True) -> tuple[Mesh, np.ndarray]:
    """Legs, torso, arms and head within a box l x w x h (x = facing direction)."""
    l, w, h = (float(v) for v in size)
    hip, shoulder, neck = 0.50 * h, 0.80 * h, 0.86 * h
    stride = (l / 2 - 0.1) * (rng.uniform(0.6, 1.0) if walking else 0.15)
    leg_w = min(0.16, 0.25 * w)
    legs = [
        hexahedron(
            _rect(sx * stride - 0.07, sx * stride + 0.07, sy * 0.1 - leg_w / 2, sy * 0.1 + leg_w / 2),
            _rect(-0.08, 0.08, sy * 0.1 - leg_w / 2, sy * 0.1 + leg_w / 2),
            0.0,
            hip,
        )
        for sx, sy in ((1, 1), (-1, -1))
    ]
    torso_w = w - 0.2
    torso = frustum(
        (-0.12, 0.12),
        (-torso_w / 2 + 0.04, torso_w / 2 - 0.04),
        (-0.13, 0.13),
        (-torso_w / 2, torso_w / 2),
        hip,
        shoulder,
    )
    swing = stride * 0.6
    arms = [
        hexahedron(
            _rect(-sx * swing - 0.05, -sx * swing + 0.05, sy * w / 2 - 0.1 * sy - 0.05, sy * w / 2 - 0.1 * sy + 0.05),
            _rect(-0.05, 0.05, sy * (torso_w / 2 + 0.03) - 0.05, sy * (torso_w / 2 + 0.03) + 0.05),
            0.5 * h,
            shoulder,
        )
        for sx, sy in ((1, 1), (-1, -1))
    ]
    head = cuboid(-0.1, 0.1, -0.08, 0.08, neck, h)
    neck_part = cuboid(-0.05, 0.05, -0.05, 0.05, shoulder, neck)
    return _recentre(legs + [torso] + arms + [neck_part, head], size)


def cyclist_mesh(size, rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    """A bicycle (two wheels, frame, handlebar) with a rider, box l x w x h."""
    l, w, h = (float(v) for v in size)
    d = min(0.7, l / 2.4)  # wheel diameter
    xf, xr = l / 2 - d / 2, -l / 2 + d / 2
    parts = [cuboid(x - d / 2, x + d / 2, -0.025, 0.025, 0.0, d) for x in (xf, xr)]
    seat_z = 0.62 * h * 0.9 + 0.05
    bar_z = seat_z + 0.12
    parts.append(
        hexahedron(_rect(xr, xf - 0.1, -0.03, 0.03), _rect(xr + 0.25, xf - 0.15, -0.03, 0.03), d / 2, d / 2 + 0.35)
    )  # frame
    parts.append(cuboid(xr + 0.2, xr + 0.3, -0.03, 0.03, d / 2, seat_z))  # seat tube
    parts.append(cuboid(xf - 0.2, xf - 0.12, -0.03, 0.03, d / 2, bar_z))  # head tube
    parts.append(cuboid(xf - 0.22, xf - 0.1, -w / 2, w / 2, bar_z, bar_z + 0.04))  # handlebar
    # Rider: legs down to the pedals, torso leaning forward, arms to the bar.
    parts += [cuboid(xr + 0.2, xr + 0.45, sy * 0.12 - 0.07, sy * 0.12 + 0.07, 0.22, seat_z + 0.05) for sy in (-1, 1)]
    shoulder_z = h - 0.28
    parts.append(
        hexahedron(
            _rect(xr + 0.15, xr + 0.45, -0.2, 0.2), _rect(xf - 0.55, xf - 0.3, -0.21, 0.21), seat_z + 0.05, shoulder_z
        )
    )
    parts += [
        hexahedron(
            _rect(xf - 0.5, xf - 0.4, sy * 0.2 - 0.05, sy * 0.2 + 0.05),
            _rect(xf - 0.22, xf - 0.14, sy * 0.24 - 0.04, sy * 0.24 + 0.04),
            shoulder_z - 0.05,
            bar_z + 0.04,
        )
        for sy in (-1, 1)
    ]
    parts.append(cuboid(xf - 0.5, xf - 0.3, -0.09, 0.09, shoulder_z + 0.02, h))  # head
    return _recentre(parts, size)


def tree_mesh(rng: np.random.Generator, x: float, y: float, z0: float, scale: float = 1.0) -> Mesh:
    # Crowns start above head height (street trees are pruned so).
    trunk_h = rng.uniform(2.6, 3.6) * scale
    r = rng.uniform(1.4, 2.8) * scale
    trunk = cuboid(x - 0.15, x + 0.15, y - 0.15, y + 0.15, z0, z0 + trunk_h + 0.6 * r)
    crown = blob(rng, (x, y, z0 + trunk_h + r), (r, r * rng.uniform(0.85, 1.15), r * rng.uniform(0.7, 0.9)))
    return merge([trunk, crown])


def bush_mesh(rng: np.random.Generator, x: float, y: float, z0: float) -> Mesh:
    r = rng.uniform(0.5, 1.1)
    return blob(rng, (x, y, z0 + 0.6 * r), (r * rng.uniform(1.0, 1.6), r, 0.7 * r), roughness=0.2)


def street_light_mesh(x: float, y: float, z0: float, towards: np.ndarray, height: float) -> Mesh:
    """A pole with an arm reaching over the road (`towards`: unit vector)."""
    pole = cuboid(x - 0.1, x + 0.1, y - 0.1, y + 0.1, z0, z0 + height)
    ax, ay = x + towards[0] * 1.6, y + towards[1] * 1.6
    heading = np.arctan2(towards[1], towards[0])
    arm = oriented_cuboid((x + ax) / 2, (y + ay) / 2, heading, 1.8, 0.08, z0 + height - 0.15, z0 + height - 0.05)
    lamp = oriented_cuboid(ax, ay, heading, 0.6, 0.3, z0 + height - 0.3, z0 + height - 0.1)
    return merge([pole, arm, lamp])


def sign_mesh(x: float, y: float, z0: float, heading: float) -> Mesh:
    pole = cuboid(x - 0.04, x + 0.04, y - 0.04, y + 0.04, z0, z0 + 2.6)
    plate = oriented_cuboid(x, y, heading, 0.04, 0.65, z0 + 2.0, z0 + 2.65)
    return merge([pole, plate])
