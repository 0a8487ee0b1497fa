"""Render scans of the simulated world and write them as a KITTI-layout dataset.

:func:`simulate` is what ``rote simulate`` runs. Frame ids number the scans
traversal by traversal, in driving order. Each scan is one batch task
(resumable: scans whose files all exist are skipped); every file is written
atomically, and the random numbers of a scan come from (seed, traversal,
scan), so the files are byte-identical whatever the number of workers.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from rote import __version__
from rote.data.kitti import (
    Calibration,
    Labels,
    write_calib,
    write_labels,
    write_point_labels,
    write_pose,
    write_velodyne,
)
from rote.data.traversals import Traversal, read_traversals, write_traversals
from rote.geometry.boxes import box_corners
from rote.sim import objects as obj
from rote.sim.lidar import Lidar, make_layer
from rote.sim.presets import Preset, get_preset
from rote.sim.world import CLASS_NAMES, World, seeded_rng
from rote.utils.atomic import atomic_write_text
from rote.utils.lockfile import LOCK_NAME, holds_folder_lock
from rote.utils.parallel import Task, run_batch

FILES = (("velodyne", ".bin"), ("label_2", ".txt"), ("calib", ".txt"), ("poses", ".txt"), ("point_labels", ".bin"))


def calibration(preset: Preset) -> Calibration:
    """The (constant) calibration of a preset's sensor rig: a rectified front
    camera `forward` m ahead of and `down` m below the LiDAR, axes aligned."""
    c = preset.camera
    p2 = np.array([[c.fx, 0, c.cx, c.baseline_tx], [0, c.fy, c.cy, 0], [0, 0, 1, 0]], float)
    rot = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)  # LiDAR (x fwd, y left, z up) -> camera
    tr = np.hstack([rot, -(rot @ np.array([c.forward, 0.0, -c.down]))[:, None]])
    return Calibration(p2, np.eye(3), tr)


@dataclass
class ScanData:
    points: np.ndarray
    cls: np.ndarray
    instance: np.ndarray
    labels: Labels
    label_instances: np.ndarray  # instance id of each label row
    pose: np.ndarray


class ScanSimulator:
    """Renders scans of one world: the static layer is built once, the road
    users' layer per scan."""

    def __init__(self, world: World, nthreads: int = 0):
        self.world = world
        self.preset = world.preset
        self.lidar = Lidar(self.preset.lidar)
        self.calib = calibration(self.preset)
        self.nthreads = nthreads
        st = world.static_scene()
        self.static = make_layer(st.vertices, st.triangles, st.tri_class, st.tri_instance, st.tri_reflectivity)
        self._plans = {}

    def plan(self, t: int):
        if t not in self._plans:
            self._plans = {t: self.world.traversal(t)}  # one traversal at a time is enough
        return self._plans[t]

    def scan(self, t: int, k: int) -> ScanData:
        plan = self.plan(t)
        pose = plan.pose(k)
        radius = self.preset.lidar.max_range
        state = plan.objects_at(k, radius)
        m = plan.movers
        meshes, classes, insts, refls = [], [], [], []
        for row, xy, hd in zip(state.index, state.xy, state.heading):
            mesh = obj.transform(m.meshes[row], xy[0], xy[1], hd, m.base[row])
            meshes.append(mesh)
            n = mesh.num_triangles
            classes.append(np.full(n, m.cls[row], np.uint16))
            insts.append(np.full(n, m.instance[row], np.uint16))
            refls.append(np.full(n, m.reflectivity[row], np.float32))
        layers = [self.static]
        if meshes:
            merged = obj.merge(meshes)
            layers.append(
                make_layer(
                    merged.vertices,
                    merged.triangles,
                    np.concatenate(classes),
                    np.concatenate(insts),
                    np.concatenate(refls),
                )
            )
        dirs = self.lidar.directions(plan.azimuth_phase[k])
        hits = self.lidar.cast(layers, pose, dirs, self.nthreads)
        rng = seeded_rng(self.world.seed, self.world.city, 2, t, k)
        scan = self.lidar.measure(hits, dirs, rng)

        # Everything that could get a label: road users of this instant and
        # the persistent parked cars.
        cand = [
            (int(m.instance[r]), int(m.cls[r]), xy, hd, m.size[r], mesh, m.base[r])
            for r, xy, hd, mesh in zip(state.index, state.xy, state.heading, meshes)
        ]
        for car in self.world.persistent:
            if np.linalg.norm(car.xy - pose[:2, 3]) < self.preset.label_range + 5:
                cand.append(
                    (
                        car.instance,
                        car.cls,
                        car.xy,
                        car.heading,
                        car.size,
                        obj.transform(car.mesh, car.xy[0], car.xy[1], car.heading),
                        0.0,
                    )
                )
        labels, label_ids = self._labels(cand, pose, plan.azimuth_phase[k], hits.instance, dirs)
        return ScanData(scan.points, scan.cls, scan.instance, labels, label_ids, pose)

    # ------------------------------------------------------------------ labels
    def _labels(self, cand, pose, phase, first_hit_instance, dirs=None):
        calib, cam = self.calib, self.preset.camera
        inv = np.linalg.inv(pose)
        yaw = np.arctan2(pose[1, 0], pose[0, 0])
        rows, ids = [], []
        az = self.lidar.azimuths(phase)
        el = self.lidar.elevation
        if dirs is None:
            dirs = self.lidar.directions(phase)
        for inst, cls, xy, heading, size, mesh, base in cand:
            l, w, h = size
            centre = inv[:3, :3] @ np.array([xy[0], xy[1], base + h / 2]) + inv[:3, 3]
            if np.hypot(centre[0], centre[1]) > self.preset.label_range or centre[0] <= 0.5:
                continue
            box = np.array([*centre, l, w, h, (heading - yaw + np.pi) % (2 * np.pi) - np.pi])
            corners = box_corners(box[None])[0]
            rect = calib.lidar_to_rect(corners)
            if rect[:, 2].max() <= 0.1:
                continue
            rect[:, 2] = np.maximum(rect[:, 2], 0.1)
            uv, _ = calib.rect_to_image(rect)
            x1, y1 = uv.min(axis=0)
            x2, y2 = uv.max(axis=0)
            cx1, cy1 = max(x1, 0.0), max(y1, 0.0)
            cx2, cy2 = min(x2, cam.width - 1.0), min(y2, cam.height - 1.0)
            if cx2 <= cx1 or cy2 <= cy1:
                continue
            truncated = 1.0 - (cx2 - cx1) * (cy2 - cy1) / max((x2 - x1) * (y2 - y1), 1e-9)
            # Occlusion: of the rays that would hit the object if it were
            # alone, the share that hits something else first.
            caz = np.arctan2(corners[:, 1], corners[:, 0])
            cel = np.arctan2(corners[:, 2], np.hypot(corners[:, 0], corners[:, 1]))
            cols = np.flatnonzero((az >= caz.min()) & (az <= caz.max()))
            beams = np.flatnonzero((el >= cel.min()) & (el <= cel.max()))
            if not len(cols) or not len(beams):
                continue
            ray_idx = (cols[:, None] * self.lidar.num_beams + beams[None, :]).ravel()
            alone = make_layer(
                mesh.vertices,
                mesh.triangles,
                np.ones(mesh.num_triangles, np.uint16),
                np.ones(mesh.num_triangles, np.uint16),
                np.ones(mesh.num_triangles, np.float32),
            )
            own = np.isfinite(self.lidar.cast([alone], pose, dirs[ray_idx], self.nthreads).t)
            n_alone = int(own.sum())
            n_visible = int((first_hit_instance[ray_idx][own] == inst).sum())
            if n_alone == 0 or n_visible == 0:
                continue  # the sensor cannot see it at all
            share = 1.0 - n_visible / n_alone
            occluded = 0 if share < 0.2 else (1 if share < 0.6 else 2)
            loc, dims, ry = calib.boxes_lidar_to_camera(box[None])
            alpha = (ry[0] - np.arctan2(loc[0, 0], loc[0, 2]) + np.pi) % (2 * np.pi) - np.pi
            rows.append((CLASS_NAMES[cls], truncated, occluded, alpha, (cx1, cy1, cx2, cy2), dims[0], loc[0], ry[0]))
            ids.append(inst)
        if not rows:
            return Labels.empty(), np.zeros(0, np.uint16)
        labels = Labels(
            np.array([r[0] for r in rows]),
            np.array([r[1] for r in rows]),
            np.array([r[2] for r in rows], int),
            np.array([r[3] for r in rows]),
            np.array([r[4] for r in rows]),
            np.array([r[5] for r in rows]),
            np.array([r[6] for r in rows]),
            np.array([r[7] for r in rows]),
        )
        return labels, np.array(ids, np.uint16)


# --------------------------------------------------------------------------- dataset writer

_WORKER = {}


def _init_worker(preset: Preset, seed: int, nthreads: int) -> None:
    _WORKER["sim"] = ScanSimulator(World(preset, seed), nthreads=nthreads)


def _write_scan(out: str, fid: str, t: int, k: int) -> dict:
    sim = _WORKER["sim"]
    data = sim.scan(t, k)
    root = Path(out)
    write_velodyne(root / "velodyne" / f"{fid}.bin", data.points)
    write_labels(root / "label_2" / f"{fid}.txt", data.labels)
    write_calib(root / "calib" / f"{fid}.txt", sim.calib)
    write_pose(root / "poses" / f"{fid}.txt", data.pose)
    # Last: the point labels mark the scan as complete for a resumed run.
    write_point_labels(root / "point_labels" / f"{fid}.bin", data.cls, data.instance)
    return {"points": len(data.points), "labels": len(data.labels)}


def generator_info(preset: Preset, seed: int) -> dict:
    return {
        "tool": "rote simulate",
        "rote_version": __version__,
        "preset": preset.name,
        "seed": int(seed),
        "traversals": int(preset.traversals),
        "route_length": float(preset.route_length),
        "settings": json.loads(json.dumps(asdict(preset))),
    }


def plan_frames(world: World, plans=None) -> list:
    """[(frame id, traversal, scan index, position xyz, route position)] for every scan."""
    frames, n = [], 0
    for t in range(world.preset.traversals):
        plan = plans[t] if plans is not None else world.traversal(t)
        for k in range(len(plan)):
            frames.append((f"{n:06d}", t, k, plan.pose(k)[:3, 3], float(plan.s[k])))
            n += 1
    return frames


def splits(world: World, frames) -> dict:
    """Geographically disjoint splits by position along the route: the last
    `val_fraction` of the route is val, the first part train, and
    `split_gap` metres between them (at most a quarter of the route, so
    that short routes keep both splits) belong to neither."""
    p = world.preset
    cut = (1 - p.val_fraction) * world.route.length
    gap = min(p.split_gap, 0.25 * world.route.length)
    s = np.array([f[4] for f in frames])
    ids = [f[0] for f in frames]
    if p.val_fraction == 0:
        train = list(ids)
        val = []
    else:
        train = [i for i, x in zip(ids, s) if x < cut - gap / 2]
        val = [i for i, x in zip(ids, s) if x > cut + gap / 2]
    return {"train": train, "val": val, "trainval": list(ids)}


@dataclass
class SimulationResult:
    root: Path
    frames: int
    written: int
    skipped: int
    seconds: float


@holds_folder_lock("out")
def simulate(
    out,
    preset="lyft-like",
    *,
    seed: int = 0,
    traversals: int | None = None,
    route_length: float | None = None,
    workers: int | None = None,
    progress: bool = True,
    **overrides,
) -> SimulationResult:
    """Simulate `traversals` drives of a preset's town and write them to `out`
    in the KITTI layout (see docs/data.md, "Layouts"). An existing
    output of the same settings is completed (finished scans are kept); one
    of other settings is refused."""
    if traversals is not None:
        overrides["traversals"] = traversals
    if route_length is not None:
        overrides["route_length"] = route_length
    preset = get_preset(preset, **overrides)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    root = Path(out)
    info = generator_info(preset, seed)
    _check_out_folder(root, info)

    t0 = time.perf_counter()
    world = World(preset, seed)
    plans = [world.traversal(t) for t in range(preset.traversals)]
    frames = plan_frames(world, plans)
    root.mkdir(parents=True, exist_ok=True)
    _write_layout(root, world, plans, frames, info)
    result = _write_scans(root, frames, preset, seed, workers, progress)
    return SimulationResult(root, len(frames), len(result.ran), len(result.skipped), time.perf_counter() - t0)


def _check_out_folder(root: Path, info: dict) -> None:
    """Refuses an output that is a file, a rote simulate output of other
    settings (`info` is generator_info's), or a folder holding anything else."""
    if root.exists() and not root.is_dir():
        raise ValueError(f"{root} exists and is not a folder; choose another --out")
    meta = root / "traversals.json"
    if meta.exists():
        old = read_traversals(meta).extra.get("generator")
        if old != info:
            raise ValueError(
                f"{root} already holds a dataset made with other settings "
                f"(preset {old.get('preset') if old else '?'}, seed {old.get('seed') if old else '?'}); "
                "choose another --out or delete it"
            )
    elif root.exists() and any(p.name != LOCK_NAME for p in root.iterdir()):
        raise ValueError(f"{root} exists and is not empty (and is not a rote simulate output); choose another --out")


def _write_layout(root: Path, world: World, plans: list, frames: list, info: dict) -> None:
    """traversals.json (with what the simulator knows of each instance) and the ImageSets splits."""
    travs = []
    for t in range(world.preset.traversals):
        mine = [f for f in frames if f[1] == t]
        travs.append(Traversal(str(t), [f[0] for f in mine], np.array([f[3] for f in mine])))
    # Which instance ids are which kind of object, per traversal.
    instances = []
    for plan in plans:
        m = plan.movers
        by_cat = {}
        for inst, cat, cls in zip(m.instance.tolist(), m.category, m.cls.tolist()):
            by_cat.setdefault(f"{CLASS_NAMES[cls]}:{cat}", []).append(inst)
        instances.append(by_cat)
    persistent = [c.instance for c in world.persistent]
    # traversals.json first: it is what lets a resumed run recognise the folder as its own.
    write_traversals(
        root / "traversals.json",
        travs,
        generator=info,
        persistent_instances=persistent,
        instances=instances,
        route_s={f[0]: round(f[4], 3) for f in frames},
    )
    for name, ids in splits(world, frames).items():
        atomic_write_text(root / "ImageSets" / f"{name}.txt", "".join(f"{i}\n" for i in ids))


def _write_scans(root: Path, frames: list, preset: Preset, seed: int, workers: int | None, progress: bool):
    """Render and write every scan without all its files, one batch task each."""
    tasks = [
        Task(fid, (str(root), fid, t, k), [root / d / f"{fid}{ext}" for d, ext in FILES]) for fid, t, k, _, _ in frames
    ]
    if workers is None:
        workers = min(os.cpu_count() or 1, 8)
    # With several worker processes each casts rays on one thread; alone, on all.
    nthreads = 1 if workers > 1 else 0
    return run_batch(
        _write_scan,
        tasks,
        workers=workers,
        initializer=_init_worker,
        initargs=(preset, seed, nthreads),
        desc=f"simulate {preset.name}",
        progress=progress,
    )
