"""A spinning LiDAR simulated by ray casting (Open3D's RaycastingScene).

One scan fires every beam of the beam table at `azimuth_steps` evenly
spaced azimuths (starting at a random phase, as a real sensor's first
firing is not synchronised with anything). Each ray's first hit over the
scene's layers (the static town, built once, and the road users of the
instant, built per scan) gives the range; then

* Gaussian range noise (``range_noise``),
* returns beyond ``max_range`` or nearer than ``min_range`` are lost,
* random dropout: ``dropout`` at short range, growing to 5x at ``max_range``,
  doubled for dark returns (intensity < 0.05),
* intensity from the surface's reflectivity, the incidence angle and the range.

Every return keeps the class and instance id of what it hit.
Points are in the sensor frame (x forward, y left, z up), ordered by
azimuth, then beam (top beam first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rote.sim.presets import LidarSpec


def _o3d():
    try:
        import open3d as o3d
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ImportError(
            "the simulator needs Open3D: pip install open3d-cpu (Linux x86-64) or open3d; "
            "on Debian/Ubuntu it also needs the system package libusb-1.0-0"
        ) from exc
    return o3d


@dataclass
class Layer:
    """Triangles to cast against, with per-triangle labels."""

    scene: object  # open3d.t.geometry.RaycastingScene
    tri_class: np.ndarray
    tri_instance: np.ndarray
    tri_reflectivity: np.ndarray


def make_layer(vertices, triangles, tri_class, tri_instance, tri_reflectivity) -> Layer:
    o3d = _o3d()
    # One thread for the BVH build: the result must not depend on the machine.
    scene = o3d.t.geometry.RaycastingScene(nthreads=1)
    if len(triangles):
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
    return Layer(scene, np.asarray(tri_class), np.asarray(tri_instance), np.asarray(tri_reflectivity, np.float32))


@dataclass
class RayHits:
    """First hits of every ray of a scan (before noise and dropout)."""

    t: np.ndarray  # (R,) float32 range, inf for no hit
    cls: np.ndarray  # (R,) uint16
    instance: np.ndarray  # (R,) uint16
    reflectivity: np.ndarray  # (R,) float32
    cos_incidence: np.ndarray  # (R,) float32


@dataclass
class Scan:
    points: np.ndarray  # (N, 4) float32 x y z intensity, sensor frame
    cls: np.ndarray  # (N,) uint16
    instance: np.ndarray  # (N,) uint16
    ray: np.ndarray  # (N,) int: index of the ray that made each point
    hits: RayHits  # per ray


class Lidar:
    def __init__(self, spec: LidarSpec):
        self.spec = spec
        self.elevation = np.radians(np.asarray(spec.elevations_deg, dtype=np.float64))
        self.num_beams = len(self.elevation)
        self.num_azimuths = int(spec.azimuth_steps)

    @property
    def num_rays(self) -> int:
        return self.num_beams * self.num_azimuths

    def azimuths(self, phase: float) -> np.ndarray:
        """Azimuth of each column, in (-pi, pi]."""
        a = phase + 2 * np.pi * np.arange(self.num_azimuths) / self.num_azimuths
        return np.pi - np.mod(np.pi - a, 2 * np.pi)

    def directions(self, phase: float) -> np.ndarray:
        """(R, 3) unit ray directions in the sensor frame, azimuth-major."""
        az = self.azimuths(phase)[:, None]
        el = self.elevation[None, :]
        shape = (az.shape[0], el.shape[1])
        d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.broadcast_to(np.sin(el), shape)], axis=-1)
        return d.reshape(-1, 3)

    def cast(self, layers, pose: np.ndarray, local_dirs: np.ndarray, nthreads: int = 0) -> RayHits:
        """First hit of each ray over all layers (world-frame triangles)."""
        o3d = _o3d()
        world_dirs = local_dirs @ pose[:3, :3].T
        rays = np.empty((len(local_dirs), 6), np.float32)
        rays[:, :3] = pose[:3, 3]
        rays[:, 3:] = world_dirs
        rays_t = o3d.core.Tensor(rays)
        n = len(rays)
        best = np.full(n, np.inf, np.float32)
        cls = np.zeros(n, np.uint16)
        inst = np.zeros(n, np.uint16)
        refl = np.zeros(n, np.float32)
        cos_inc = np.ones(n, np.float32)
        for layer in layers:
            if not len(layer.tri_class):
                continue
            res = layer.scene.cast_rays(rays_t, nthreads=nthreads)
            t = res["t_hit"].numpy()
            closer = t < best
            if not closer.any():
                continue
            prim = res["primitive_ids"].numpy()[closer].astype(np.int64)
            best[closer] = t[closer]
            cls[closer] = layer.tri_class[prim]
            inst[closer] = layer.tri_instance[prim]
            refl[closer] = layer.tri_reflectivity[prim]
            normals = res["primitive_normals"].numpy()[closer]
            cos_inc[closer] = np.abs(np.einsum("ij,ij->i", normals, world_dirs[closer]))
        return RayHits(best, cls, inst, refl, cos_inc)

    def measure(self, hits: RayHits, local_dirs: np.ndarray, rng: np.random.Generator) -> Scan:
        """Noise, range limits, dropout and intensity: the points the sensor reports."""
        s = self.spec
        n = len(hits.t)
        noise = rng.standard_normal(n).astype(np.float64) * s.range_noise
        drop_draw = rng.random(n)
        int_noise = rng.standard_normal(n) * 0.02
        t = hits.t.astype(np.float64)
        finite = np.isfinite(t)
        r = np.where(finite, t + noise, np.inf)
        tt = np.where(finite, t, 0.0)
        intensity = hits.reflectivity * (0.3 + 0.7 * hits.cos_incidence) * np.exp(-tt / 150.0) + int_noise
        intensity = np.clip(intensity, 0.0, 1.0)
        p_drop = s.dropout * (1 + 4 * (tt / s.max_range) ** 2) * np.where(intensity < 0.05, 2.0, 1.0)
        keep = finite & (r >= s.min_range) & (r <= s.max_range) & (drop_draw >= p_drop)
        idx = np.flatnonzero(keep)
        xyz = local_dirs[idx] * r[idx, None]
        pts = np.column_stack([xyz, intensity[idx]]).astype(np.float32)
        return Scan(pts, hits.cls[idx], hits.instance[idx], idx, hits)
