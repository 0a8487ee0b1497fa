"""Synthetic workloads shared by the benchmark scripts (fixed seeds)."""

from __future__ import annotations

import numpy as np


def street_traversals(
    num_traversals: int = 5,
    points_per_traversal: int = 1_500_000,
    extent: float = 160.0,
    scan_points: int = 120_000,
    seed: int = 0,
):
    """T aggregated traversals of a 160 m x 160 m street grid, and one scan.

    Static surfaces (ground, building walls along a street grid, poles and
    bushes as clutter) are resampled independently in every traversal; each
    traversal also has its own mobile objects (car-sized blobs). The scan is
    a LiDAR-like sampling around a sensor at the centre: dense near, sparse far.
    """
    rng = np.random.default_rng(seed)
    streets = np.arange(10.0, extent, 40.0)  # street centre lines along x and y
    poles = rng.uniform(0, extent, (400, 2))
    bushes = rng.uniform(0, extent, (300, 2))

    def static_surfaces(n):
        n_ground, n_wall, n_clutter = int(0.6 * n), int(0.3 * n), n - int(0.6 * n) - int(0.3 * n)
        ground = np.column_stack([rng.uniform(0, extent, (n_ground, 2)), rng.normal(0, 0.02, n_ground)])
        # Walls 8 m either side of each street, 0-8 m high.
        k = rng.integers(0, len(streets), n_wall)
        side = rng.choice([-8.0, 8.0], n_wall)
        along = rng.uniform(0, extent, n_wall)
        vertical = rng.random(n_wall) < 0.5
        wx = np.where(vertical, streets[k] + side, along)
        wy = np.where(vertical, along, streets[k] + side)
        walls = np.column_stack([wx, wy, rng.uniform(0, 8, n_wall)])
        # Clutter: thin poles and roundish bushes.
        n_pole = n_clutter // 2
        c = poles[rng.integers(0, len(poles), n_pole)] + rng.normal(0, 0.08, (n_pole, 2))
        pole_pts = np.column_stack([c, rng.uniform(0, 5, n_pole)])
        n_bush = n_clutter - n_pole
        b = bushes[rng.integers(0, len(bushes), n_bush)]
        bush_pts = np.column_stack([b + rng.normal(0, 0.6, (n_bush, 2)), np.abs(rng.normal(0.5, 0.4, n_bush))])
        return np.concatenate([ground, walls, pole_pts, bush_pts])

    def mobile_objects(n):
        centres = rng.uniform(0, extent, (60, 2))
        k = rng.integers(0, len(centres), n)
        local = rng.uniform([-2.2, -0.9, 0.0], [2.2, 0.9, 1.6], (n, 3))
        return local + np.column_stack([centres[k], np.zeros(n)])

    traversals = []
    for _ in range(num_traversals):
        n_mobile = points_per_traversal // 50
        cloud = np.concatenate([static_surfaces(points_per_traversal - n_mobile), mobile_objects(n_mobile)])
        traversals.append(cloud.astype(np.float32))
    # The scan: surfaces again, kept with probability falling with range.
    pool = static_surfaces(scan_points * 8)
    d = np.linalg.norm(pool[:, :2] - extent / 2, axis=1)
    keep = rng.random(len(pool)) < np.clip(8.0 / (d + 1.0), 0, 1)
    scan = pool[keep]
    scan = scan[rng.permutation(len(scan))[:scan_points]]
    return traversals, scan.astype(np.float32)
