"""One traversal: a drive along the route with its own ego speed, lateral
offset in the lane and start point (all seeded from (seed, t)), the sensor
poses of its scans and its road users (:mod:`rote.sim.traffic`), which move
during the drive: :meth:`TraversalPlan.objects_at` gives where each is when
a scan is taken.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rote.sim.town import LANE_OFFSET, seeded_rng
from rote.sim.traffic import FOLLOW, PINGPONG, STATIC, WRAP, draw_road_users, non_overlapping

if TYPE_CHECKING:
    from rote.sim.world import World

__all__ = ["ObjectState", "TraversalPlan"]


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
        rng = seeded_rng(world.seed, world.city, 1, t)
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
        self.movers = draw_road_users(rng, world, self.speed)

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

    def objects_at(self, k: int, radius: float) -> ObjectState:
        """Road users present at scan k within `radius` of the sensor, with
        overlapping ones removed (the ego first, then by priority)."""
        m = self.movers
        xy, heading, present = self._positions(k)
        near = present & (np.linalg.norm(xy - self.xy[k], axis=1) < radius + np.linalg.norm(m.size[:, :2], axis=1))
        idx = np.flatnonzero(near)
        idx = idx[np.lexsort((idx, m.priority[idx]))]
        keep = non_overlapping(xy[idx], heading[idx], m.size[idx, :2], self.xy[k], self.heading[k])
        idx = np.sort(idx[keep])
        return ObjectState(idx, xy[idx], wrap_angle(heading[idx]))

    def _positions(self, k: int):
        """Positions (K, 2), headings (K,) and presence (K,) of all road users at scan k."""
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

        # FOLLOW cars exist only while their place on the route is on it.
        fo = m.kind == FOLLOW
        s = self.s[k] + m.u0[fo]
        inside = (s >= 0) & (s <= self.world.route.length)
        pos, hd = self.world.route.at(s)
        left = np.column_stack([-np.sin(hd), np.cos(hd)])
        xy[fo] = pos + left * m.lateral[fo][:, None]
        heading[fo] = hd
        present[np.flatnonzero(fo)[~inside]] = False
        return xy, heading, present


def wrap_angle(a):
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
