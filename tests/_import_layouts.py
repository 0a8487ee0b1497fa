"""Small simulated worlds written in other datasets' layouts, by hand (not
with rote's importers), for the importer tests. The truth (poses, labels,
PP-scores of the world in rote's own layout) is known.

The formulas here are rewritten from the datasets' documented conventions:
Lyft-KITTI pose = E . L . Rz(pi) with the oxts angles made by scipy's
``as_euler('xyz')``; nuScenes-style sensor -> world = E(ego_pose) .
C(calibrated_sensor), quaternions w x y z, box sizes w l h.
"""

from __future__ import annotations

import atexit
import dataclasses
import json
import pickle
import shutil
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from rote.data import KittiDataset
from rote.sim import get_preset, simulate

_CACHE: dict = {}
_TMP = Path(tempfile.mkdtemp(prefix="rote-import-tests-"))
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)


def world(route_length=120.0, traversals=3, seed=1, azimuth_steps=200, preset="lyft-like"):
    """A simulated world in rote's layout (made once per test session)."""
    key = (route_length, traversals, seed, azimuth_steps, preset)
    if key not in _CACHE:
        p = get_preset(preset)
        pr = get_preset(p, route_length=route_length, traversals=traversals,
                        lidar=dataclasses.replace(p.lidar, azimuth_steps=azimuth_steps))
        root = _TMP / f"world-{len(_CACHE)}"
        simulate(root, pr, seed=seed, workers=1, progress=False)
        _CACHE[key] = root
    return _CACHE[key]


def world_ppscores(root, mode="map"):
    """rote ppscore on the world itself (once)."""
    from rote.jobs import run_ppscore_job

    key = ("pp", str(root), mode)
    if key not in _CACHE:
        _CACHE[key] = run_ppscore_job(root, mode=mode, output=f"ppscore_{mode}", progress=False, report=False)
    return _CACHE[key]


def rz(a):
    m = np.eye(4)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return m


def rot4(r):
    m = np.eye(4)
    m[:3, :3] = r
    return m


# ----------------------------------------------------------------------------- Lyft in KITTI form


def lever_arm(t):
    """Native Lyft LiDAR -> ego of traversal t: turned ~180 degrees about z,
    a few tenths of a degree off, 1.2 m ahead of the ego origin, 1.8 m up."""
    r = Rotation.from_euler("xyz", [0.004 * (t + 1), -0.003, np.pi + 0.002 * t]).as_matrix()
    m = rot4(r)
    m[:3, 3] = [1.2 + 0.05 * t, 0.02 * t, 1.8]
    return m


def write_lyft_kitti(src_root, dst, *, names=None, kitti2nu=False, track_format="json"):
    """The world as the MODEST/Rote-DA Lyft-KITTI conversion would write it.
    Returns (track list path, {frame id: E (ego -> world)}, {frame id: L})."""
    ds = KittiDataset(src_root)
    train = Path(dst) / "training"
    for d in ("velodyne", "oxts", "l2e", "calib", "label_2"):
        (train / d).mkdir(parents=True, exist_ok=True)
    k = rz(np.pi / 2) if kitti2nu else rz(np.pi)
    egos, l2es, tracks = {}, {}, []
    for t, trav in enumerate(ds.traversals):
        l32 = lever_arm(t).astype(np.float32)
        l64 = l32.astype(np.float64)
        track = []
        for fid in trav.frames:
            pose = ds.pose(fid)
            e = pose @ np.linalg.inv(l64 @ k)  # so that E . L . K is the world's pose
            egos[fid], l2es[fid] = e, l64
            xyz = e[:3, 3]
            rpy = Rotation.from_matrix(e[:3, :3]).as_euler("xyz")
            (train / "oxts" / f"{fid}.txt").write_text(" ".join(str(float(v)) for v in [*xyz, *rpy]))
            np.save(train / "l2e" / f"{fid}.npy", l32)
            shutil.copyfile(ds.path("velodyne", fid), train / "velodyne" / f"{fid}.bin")
            calib_text = ds.path("calib", fid).read_text().splitlines()
            imu = (np.linalg.inv(k) @ np.linalg.inv(l64))[:3]
            calib_text = [ln for ln in calib_text if not ln.startswith("Tr_imu_to_velo")]
            calib_text.append("Tr_imu_to_velo: " + " ".join(f"{v:.12e}" for v in imu.ravel()))
            (train / "calib" / f"{fid}.txt").write_text("\n".join(calib_text) + "\n")
            lab = ds.path("label_2", fid).read_text()
            if names is not None:
                lab = "".join(" ".join([names, *ln.split()[1:]]) + "\n" for ln in lab.splitlines() if ln.split())
            (train / "label_2" / f"{fid}.txt").write_text(lab)
            track.append(int(fid))
        tracks.append(track)
    if track_format == "json":
        path = Path(dst) / "tracks.json"
        path.write_text(json.dumps(tracks))
    else:
        path = Path(dst) / "tracks.pkl"
        path.write_bytes(pickle.dumps(tracks))
    return path, egos, l2es


# ----------------------------------------------------------------------------- KITTI odometry

CAM_TO_ROTE = np.array([[0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)


def tr_velo_to_cam(t):
    """A KITTI-like LiDAR -> camera 0 extrinsic, slightly different per sequence."""
    r = CAM_TO_ROTE[:3, :3].T @ Rotation.from_euler("xyz", [0.002 * t, 0.01, -0.004]).as_matrix()
    m = rot4(r)
    m[:3, 3] = [-0.004, -0.07 - 0.001 * t, -0.27]
    return m


def write_kitti_odometry(src_root, dst, *, per_sequence_frame=False, semantic=True, bias=None):
    """The world as KITTI odometry sequences (one per traversal). Camera poses
    are A^-1 . P . Tr^-1 (A: camera axes -> rote's), in the world frame, or
    relative to each sequence's first scan (KITTI's own convention) with
    `per_sequence_frame`. `bias`: {sequence index: 4x4} applied to the
    world frame of that sequence."""
    ds = KittiDataset(src_root)
    seqs = Path(dst) / "sequences"
    for t, trav in enumerate(ds.traversals):
        sd = seqs / f"{t:02d}"
        (sd / "velodyne").mkdir(parents=True, exist_ok=True)
        tr = tr_velo_to_cam(t)
        p2 = np.array([[707.0, 0, 601.0, 45.0], [0, 707.0, 183.0, -0.3], [0, 0, 1, 0.005]])
        p0 = p2.copy()
        p0[:, 3] = 0
        (sd / "calib.txt").write_text("".join(f"{n}: " + " ".join(f"{v:.12e}" for v in m.ravel()) + "\n"
                                              for n, m in (("P0", p0), ("P1", p0), ("P2", p2), ("P3", p2),
                                                           ("Tr", tr[:3]))))
        lines = []
        first = None
        for i, fid in enumerate(trav.frames):
            pose = ds.pose(fid)
            if bias is not None and t in bias:
                pose = bias[t] @ pose
            cam = np.linalg.inv(CAM_TO_ROTE) @ pose @ np.linalg.inv(tr)
            if per_sequence_frame:
                if first is None:
                    first = cam
                cam = np.linalg.inv(first) @ cam
            lines.append(" ".join(f"{v:.12e}" for v in cam[:3].ravel()))
            shutil.copyfile(ds.path("velodyne", fid), sd / "velodyne" / f"{i:06d}.bin")
        pfile = sd / "poses.txt" if semantic else Path(dst) / "poses" / f"{t:02d}.txt"
        pfile.parent.mkdir(parents=True, exist_ok=True)
        pfile.write_text("\n".join(lines) + "\n")
    return seqs
