"""The route the ego drives: a staircase of eastward and northward legs along
the street grid with rounded corners, so that the start and the end of the
route lie in different parts of the town (train / val regions).

Coordinates: world x east, y north.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TURN_RADIUS", "Route", "route_for"]

TURN_RADIUS = 12.0  # of the route's centre line at corners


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


def route_for(block_x: float, block_y: float, length: float) -> Route:
    """The route of a town with blocks `block_x` by `block_y`, cut to `length` metres."""
    route = round_corners(staircase(block_x, block_y, length), TURN_RADIUS)
    if route.length > length:
        keep = route.s <= length
        route = Route(route.s[keep], route.xy[keep], route.heading[keep], route.waypoints)
    return route


def staircase(block_x: float, block_y: float, length: float) -> np.ndarray:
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


def round_corners(way: np.ndarray, radius: float, spacing: float = 0.1) -> Route:
    """The polyline `way` (right-angle corners) with each corner replaced by a
    quarter circle of `radius`, sampled every `spacing` metres or closer."""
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
        pieces.append(_straight(start, end, d1, spacing))
        if d2 is None:
            pieces.append(np.array([[end[0], end[1], np.arctan2(d1[1], d1[0])]]))
            break
        pieces.append(_arc(end, d1, d2, radius, spacing))
        start = b + radius * d2
    dense = np.concatenate(pieces)
    xy = dense[:, :2]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    return Route(s, xy, np.unwrap(dense[:, 2]), way)


def _straight(start, end, d1, spacing) -> np.ndarray:
    """(x, y, heading) samples from `start` towards `end` (excluded), heading along `d1`."""
    n = max(2, int(np.ceil(np.linalg.norm(end - start) / spacing)) + 1)
    u = np.linspace(0, 1, n)[:-1]
    seg = start + u[:, None] * (end - start)
    return np.column_stack([seg, np.full(len(seg), np.arctan2(d1[1], d1[0]))])


def _arc(end, d1, d2, radius, spacing) -> np.ndarray:
    """(x, y, heading) samples of the quarter circle from `end` (where the leg along
    `d1` stops) turning towards `d2` (its last point excluded)."""
    turn = np.sign(d1[0] * d2[1] - d1[1] * d2[0])  # +1 left, -1 right
    left = np.array([-d1[1], d1[0]])
    centre = end + turn * radius * left
    a0 = np.arctan2(end[1] - centre[1], end[0] - centre[0])
    m = max(4, int(np.ceil(radius * np.pi / 2 / spacing)))
    ang = a0 + turn * np.linspace(0, np.pi / 2, m + 1)[:-1]
    arc = centre + radius * np.column_stack([np.cos(ang), np.sin(ang)])
    h0 = np.arctan2(d1[1], d1[0])
    return np.column_stack([arc, h0 + turn * np.linspace(0, np.pi / 2, m + 1)[:-1]])
