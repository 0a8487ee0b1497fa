"""A small synthetic street, made on the fly, for `rote ppscore --example`.

Three traversals of the same 60 m stretch of road: two without cars and one
with parked cars. Surfaces (road, sidewalks, building walls, poles) are
sampled like a LiDAR would see them from the road: denser near the sensor
path. The scan to score is a fresh sampling of the traversal with cars.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LENGTH = 60.0  # metres of road along x
HALF_ROAD = 5.0  # road half-width; sidewalks to 8 m, walls at 8 m


@dataclass
class ExampleScene:
    traversals: list[np.ndarray]  # (M_t, 3) float32, world frame
    scan: np.ndarray  # (N, 3) float32, world frame
    scan_is_car: np.ndarray  # (N,) bool: ground truth, the scan point lies on a car
    car_boxes: np.ndarray  # (K, 7) LiDAR boxes of the cars


def _sample_rect(rng, n, x0, x1, y0, y1, z0, z1):
    return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(z0, z1, n)])


def _background(rng, density: float) -> np.ndarray:
    parts = [
        _sample_rect(rng, int(300 * density * LENGTH), 0, LENGTH, -8, 8, -0.02, 0.02),  # road + sidewalks
        _sample_rect(rng, int(40 * density * LENGTH), 0, LENGTH, 8.0, 8.05, 0, 6),  # left facade
        _sample_rect(rng, int(40 * density * LENGTH), 0, LENGTH, -8.05, -8.0, 0, 6),  # right facade
    ]
    for x in np.arange(5.0, LENGTH, 10.0):  # street-light poles on both sides
        for y in (-6.5, 6.5):
            h = rng.uniform(0, 5, int(200 * density))
            a = rng.uniform(0, 2 * np.pi, h.size)
            parts.append(np.column_stack([x + 0.1 * np.cos(a), y + 0.1 * np.sin(a), h]))
    pts = np.concatenate(parts)
    # LiDAR-like thinning: fewer returns far from the sensor path (y = 0).
    keep = rng.random(len(pts)) < np.clip(3.0 / (1.0 + np.abs(pts[:, 1])), 0.15, 1.0)
    return pts[keep]


def _cars(rng, boxes: np.ndarray, density: float) -> np.ndarray:
    parts = []
    for x, y, z, dx, dy, dz, _ in boxes:
        # Body (lower 60 %) plus a narrower cabin, surface samples.
        n = int(1500 * density)
        body = _sample_rect(rng, n, -dx / 2, dx / 2, -dy / 2, dy / 2, -dz / 2, dz * 0.1)
        cabin = _sample_rect(rng, n // 2, -dx / 4, dx / 4, -dy / 2 * 0.9, dy / 2 * 0.9, dz * 0.1, dz / 2)
        local = np.concatenate([body, cabin])
        # Keep points near the box surface (a hollow shell is what LiDAR sees).
        parts.append(local + [x, y, z])
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def make_example_scene(seed: int = 0, density: float = 1.0) -> ExampleScene:
    rng = np.random.default_rng(seed)
    xs = np.arange(6.0, LENGTH - 4.0, 7.5)
    ys = np.where(rng.random(xs.size) < 0.5, -HALF_ROAD + 1.2, HALF_ROAD - 1.2)
    boxes = np.column_stack(
        [
            xs + rng.uniform(-1, 1, xs.size),
            ys,
            np.full(xs.size, 0.8),
            np.full(xs.size, 4.2),
            np.full(xs.size, 1.8),
            np.full(xs.size, 1.6),
            rng.uniform(-0.1, 0.1, xs.size),
        ]
    )
    traversals = [_background(rng, density), _background(rng, density)]
    traversals.append(np.concatenate([_background(rng, density), _cars(rng, boxes, density)]))
    scan_bg = _background(rng, density * 0.5)
    scan_cars = _cars(rng, boxes, density * 0.5)
    scan = np.concatenate([scan_bg, scan_cars]).astype(np.float32)
    is_car = np.concatenate([np.zeros(len(scan_bg), bool), np.ones(len(scan_cars), bool)])
    return ExampleScene([t.astype(np.float32) for t in traversals], scan, is_car, boxes)
