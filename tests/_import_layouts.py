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
        pr = get_preset(
            p,
            route_length=route_length,
            traversals=traversals,
            lidar=dataclasses.replace(p.lidar, azimuth_steps=azimuth_steps),
        )
        root = _TMP / f"world-{len(_CACHE)}"
        simulate(root, pr, seed=seed, workers=1, progress=False)
        _CACHE[key] = root
    return _CACHE[key]


def world_ppscores(root, mode="map"):
    """rote ppscore on the world itself (once)."""
    from rote.method.ppscore_job import run_ppscore_job

    key = ("pp", str(root), mode)
    if key not in _CACHE:
        _CACHE[key] = run_ppscore_job(root, mode=mode, output=f"ppscore_{mode}", progress=False, report=False)
    return _CACHE[key]


def kitti_world(root: Path, route_length: float = 100.0, traversals: int = 2) -> Path:
    """The training tests' kitti-like world, seed 0, 500 firings per turn,
    the last 30 % of each drive val after a 20 m gap (route 100 m, two
    traversals: 22 train and 8 val scans)."""
    import dataclasses

    from rote.sim import get_preset, simulate

    p = get_preset("kitti-like")
    lidar = dataclasses.replace(p.lidar, azimuth_steps=500)
    p = get_preset(p, route_length=route_length, traversals=traversals, lidar=lidar, val_fraction=0.3, split_gap=20.0)
    simulate(root, p, seed=0, workers=1, progress=False)
    return root


def linked_copy(src: Path, dst: Path, ppscores: bool = False) -> Path:
    """`src`'s files and folders linked into the new folder `dst`, without its
    PP-score folders unless `ppscores` (a job writes its own). A new file or
    folder in `dst` stays there; a file written inside a linked folder lands in `src`."""
    dst.mkdir(parents=True)
    for entry in src.iterdir():
        if ppscores or not entry.name.startswith("ppscore"):
            (dst / entry.name).symlink_to(entry.resolve(), target_is_directory=entry.is_dir())
    return dst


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
        (sd / "calib.txt").write_text(
            "".join(
                f"{n}: " + " ".join(f"{v:.12e}" for v in m.ravel()) + "\n"
                for n, m in (("P0", p0), ("P1", p0), ("P2", p2), ("P3", p2), ("Tr", tr[:3]))
            )
        )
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


# ----------------------------------------------------------------------------- nuScenes-style tables

FLAVOUR_K = {"nuscenes": rz(np.pi / 2), "lyft": rz(np.pi), "ithaca365": np.eye(4)}
CATEGORY = {
    "nuscenes": {"Car": "vehicle.car", "Pedestrian": "human.pedestrian.adult", "Cyclist": "vehicle.bicycle"},
    "lyft": {"Car": "car", "Pedestrian": "pedestrian", "Cyclist": "bicycle"},
    "ithaca365": {"Car": "car", "Pedestrian": "pedestrian", "Cyclist": "bicyclist"},
}
ITHACA_DATES = ["11-19-2021", "11-22-2021", "12-01-2021", "12-06-2021"]


def quat_wxyz(r):
    x, y, z, w = Rotation.from_matrix(r).as_quat()
    return [float(w), float(x), float(y), float(z)]


def sensor_to_ego(t, flavour):
    """Native LiDAR -> ego of traversal t (the flavour's turn, a little off)."""
    m = FLAVOUR_K[flavour] @ rot4(Rotation.from_euler("xyz", [0.003 * t, -0.002, 0.004 * t]).as_matrix())
    m[:3, 3] = [0.9 + 0.1 * t, -0.03 * t, 1.75]
    return m


def write_tables(src_root, dst, flavour, *, key_every=2, location_spacing=12.0, bad_pos_type=(), hgt=None):
    """The world as nuScenes-style JSON tables: one scene per traversal, every
    `key_every`-th scan a keyframe (sample), the others sweeps. Ithaca365:
    keyframes are instead the scans nearest to places every
    `location_spacing` m of route (one per traversal and place), each with a
    location_token; `bad_pos_type` lists (traversal, keyframe index) whose
    bestpos is inaccurate; `hgt[t]` the height error of traversal t.
    Returns {frame id: sample_data token} and {frame id: sample token or ""}."""
    ds = KittiDataset(src_root)
    root = Path(dst)
    tdir = root / {"nuscenes": "v1.0-test", "lyft": "train_data", "ithaca365": "v1.1"}[flavour]
    tdir.mkdir(parents=True, exist_ok=True)
    k = FLAVOUR_K[flavour]
    cols = 4 if flavour == "ithaca365" else 5
    T = {
        name: []
        for name in (
            "scene",
            "sample",
            "sample_data",
            "ego_pose",
            "calibrated_sensor",
            "sensor",
            "log",
            "sample_annotation",
            "instance",
            "category",
            "attribute",
            "visibility",
            "map",
        )
    }
    T["sensor"] = [
        {"token": "sen_lidar", "channel": "LIDAR_TOP", "modality": "lidar"},
        {"token": "sen_cam", "channel": "CAM_FRONT", "modality": "camera"},
    ]
    T["category"] = [{"token": f"cat_{c}", "name": n, "description": ""} for c, n in CATEGORY[flavour].items()]
    T["visibility"] = [{"token": "1", "level": "v80-100", "description": ""}]
    sd_tokens, sample_tokens = {}, {}
    route_s = ds.traversals.extra["route_s"]
    locations = []
    for t, trav in enumerate(ds.traversals):
        log = f"log{t}"
        T["log"].append(
            {
                "token": log,
                "logfile": log,
                "vehicle": "v",
                "date_captured": "2021-11-19",
                "location": "boston-seaport" if flavour == "nuscenes" else "somewhere",
            }
        )
        c_lidar = sensor_to_ego(t, flavour)
        T["calibrated_sensor"].append(
            {
                "token": f"cs{t}",
                "sensor_token": "sen_lidar",
                "translation": c_lidar[:3, 3].tolist(),
                "rotation": quat_wxyz(c_lidar[:3, :3]),
                "camera_intrinsic": [],
            }
        )
        T["calibrated_sensor"].append(
            {
                "token": f"cscam{t}",
                "sensor_token": "sen_cam",
                "translation": [1.5, 0, 1.5],
                "rotation": [0.5, -0.5, 0.5, -0.5],
                "camera_intrinsic": [[1000, 0, 800], [0, 1000, 450], [0, 0, 1]],
            }
        )
        frames = trav.frames
        if flavour == "ithaca365":
            s = np.array([route_s[f] for f in frames])
            keys = {}
            for j, place in enumerate(np.arange(s.min() + 2, s.max() - 2, location_spacing)):
                i = int(np.argmin(np.abs(s - place)))
                if abs(s[i] - place) < 4 and i not in keys:
                    keys[i] = f"loc{j}"
            locations += list(keys.values())
        else:
            keys = {i: None for i in range(0, len(frames), key_every)}
        scene = f"scene{t}"
        name = ITHACA_DATES[t] if flavour == "ithaca365" else f"scene-{t:04d}"
        key_list = sorted(keys)
        samples = [f"s{t}_{i}" for i in key_list]
        for a, i in enumerate(key_list):
            T["sample"].append(
                {
                    "token": samples[a],
                    "timestamp": 1_000_000 * t + 500_000 * i,
                    "scene_token": scene,
                    "prev": samples[a - 1] if a else "",
                    "next": samples[a + 1] if a + 1 < len(samples) else "",
                }
            )
        T["scene"].append(
            {
                "token": scene,
                "name": name,
                "description": "",
                "log_token": log,
                "nbr_samples": len(samples),
                "first_sample_token": samples[0],
                "last_sample_token": samples[-1],
            }
        )
        sds = [f"sd{t}_{i}" for i in range(len(frames))]
        for i, fid in enumerate(frames):
            pose = ds.pose(fid)
            e = pose @ np.linalg.inv(k) @ np.linalg.inv(c_lidar)  # so that E . C . K is the world's pose
            ep = f"ep{t}_{i}"
            T["ego_pose"].append(
                {
                    "token": ep,
                    "translation": e[:3, 3].tolist(),
                    "rotation": quat_wxyz(e[:3, :3]),
                    "timestamp": 1_000_000 * t + 250_000 * i,
                }
            )
            pts = ds.points(fid).astype(np.float64)
            native = pts.copy()
            native[:, :3] = pts[:, :3] @ k[:3, :3].T
            if cols == 5:
                native = np.column_stack([native, np.arange(len(native)) % 40])
            is_key = i in keys
            a = key_list.index(i) if is_key else int(np.searchsorted(key_list, i))
            sample = samples[min(a, len(samples) - 1)]
            if flavour == "nuscenes":
                fn = f"{'samples' if is_key else 'sweeps'}/LIDAR_TOP/n{t}_{i}.pcd.bin"
            elif flavour == "lyft":
                fn = f"lidar/host-a00{t}_lidar1_{1000 * t + i}.bin"
            else:
                fn = f"data/LIDAR_TOP/{t}_{i}.bin"
            (root / fn).parent.mkdir(parents=True, exist_ok=True)
            native.astype("<f4").tofile(root / fn)
            rec = {
                "token": sds[i],
                "sample_token": sample,
                "ego_pose_token": ep,
                "calibrated_sensor_token": f"cs{t}",
                "filename": fn,
                "fileformat": "bin" if flavour != "nuscenes" else "pcd",
                "width": 0,
                "height": 0,
                "timestamp": 1_000_000 * t + 250_000 * i,
                "is_key_frame": is_key,
                "prev": sds[i - 1] if i else "",
                "next": sds[i + 1] if i + 1 < len(sds) else "",
            }
            if flavour == "ithaca365":
                bad = (t, key_list.index(i)) in bad_pos_type if is_key else False
                rec["location_token"] = keys[i] if is_key else ""
                rec["bestpos"] = {
                    "field.pos_type.type": 16 if bad else 56,
                    "field.hgt_stdev": float((hgt or {}).get(t, 0.01 * (t + 1))),
                }
            T["sample_data"].append(rec)
            sd_tokens[fid] = sds[i]
            sample_tokens[fid] = sample if is_key else ""
            if is_key:
                T["sample_data"].append(
                    {
                        "token": f"cam{t}_{i}",
                        "sample_token": sample,
                        "ego_pose_token": ep,
                        "calibrated_sensor_token": f"cscam{t}",
                        "filename": f"samples/CAM/{t}_{i}.jpg",
                        "fileformat": "jpg",
                        "width": 1600,
                        "height": 900,
                        "timestamp": 0,
                        "is_key_frame": True,
                        "prev": "",
                        "next": "",
                    }
                )
                boxes, names = ds.boxes(fid)
                for b, (box, cname) in enumerate(zip(boxes, names)):
                    c = pose[:3, :3] @ box[:3] + pose[:3, 3]
                    r = pose[:3, :3] @ Rotation.from_euler("z", box[6]).as_matrix()
                    tok = f"a{t}_{i}_{b}"
                    T["instance"].append(
                        {
                            "token": f"i{tok}",
                            "category_token": f"cat_{cname}",
                            "nbr_annotations": 1,
                            "first_annotation_token": tok,
                            "last_annotation_token": tok,
                        }
                    )
                    T["sample_annotation"].append(
                        {
                            "token": tok,
                            "sample_token": sample,
                            "instance_token": f"i{tok}",
                            "attribute_tokens": [],
                            "visibility_token": "1",
                            "translation": c.tolist(),
                            "size": [box[4], box[3], box[5]],
                            "rotation": quat_wxyz(r),
                            "num_lidar_pts": 10,
                            "num_radar_pts": 0,
                            "prev": "",
                            "next": "",
                        }
                    )
    T["map"] = [
        {
            "token": "map0",
            "log_tokens": [r["token"] for r in T["log"]],
            "category": "semantic_prior",
            "filename": "maps/map.png",
        }
    ]
    (root / "maps").mkdir(exist_ok=True)
    import matplotlib.image

    matplotlib.image.imsave(root / "maps" / "map.png", np.zeros((4, 4)))
    if flavour == "ithaca365":
        T["locations"] = [{"token": loc, "description": ""} for loc in dict.fromkeys(locations)]
        T["weather"], T["object_ann"] = [], []
    for name, rows in T.items():
        (tdir / f"{name}.json").write_text(json.dumps(rows))
    return sd_tokens, sample_tokens
