"""`rote import lyft-kitti` and the PP-score job on it at Lyft's scale.

    python benchmarks/bench_import.py                      # ~2,000 scans: 10 drives of 400 m, 2 m apart
    python benchmarks/bench_import.py --data DIR           # keep / reuse the simulated world in DIR
    python benchmarks/bench_import.py --traversals 3 --route-length 120 --authors-scans 10   # a quick run

Simulates a lyft-like world (timed apart; skipped when DIR already holds
it), writes it as the MODEST / Rote-DA Lyft-KITTI conversion would (oxts,
l2e, calib with Tr_imu_to_velo, labels, a JSON track list; the velodyne
files are symlinks to the world's), then times, each in a fresh process
so that its peak memory is its own:

* ``rote import lyft-kitti`` (links, poses cross-checked);
* ``rote ppscore --mode map`` on every scan;
* ``rote ppscore --mode authors`` on an even sample of --authors-scans scans.

and projects each to Lyft's 11,873 training scans (the authors' scored
set; 101 drives, 12,725 scans in the train track list) by scaling the
per-scan time with the number of scans (and, for a set small enough for
one map, the index memory with the number of scans; a larger one is scored
tile by tile, its memory that of the densest tile). Points per scan are
printed: the projection assumes Lyft's scans are about as large.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

LYFT_TRAIN_SCANS = 11_873  # scored by the authors
LYFT_TRAIN_TRACK_SCANS = 12_725  # in their train track list: the map index holds these


def _rz(a):
    m = np.eye(4)
    m[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return m


def write_lyft_kitti(world, dst) -> Path:
    """The world in the Lyft-KITTI conversion's layout; returns the track list."""
    from rote.data import KittiDataset

    ds = KittiDataset(world)
    train = Path(dst) / "training"
    for d in ("velodyne", "oxts", "l2e", "calib", "label_2"):
        (train / d).mkdir(parents=True, exist_ok=True)
    k = _rz(np.pi)
    l2e = k.copy()  # native LiDAR -> ego: turned 180 degrees, 1.3 m ahead, 1.8 m up
    l2e[:3, 3] = [1.3, 0.0, 1.8]
    l32 = l2e.astype(np.float32)
    imu = (np.linalg.inv(k) @ np.linalg.inv(l32.astype(float)))[:3]
    tracks = []
    for trav in ds.traversals:
        for fid in trav.frames:
            e = ds.pose(fid) @ np.linalg.inv(l32.astype(float) @ k)
            r = e[:3, :3]
            roll, pitch, yaw = (
                np.arctan2(r[2, 1], r[2, 2]),
                -np.arcsin(np.clip(r[2, 0], -1, 1)),
                np.arctan2(r[1, 0], r[0, 0]),
            )
            (train / "oxts" / f"{fid}.txt").write_text(" ".join(str(float(v)) for v in [*e[:3, 3], roll, pitch, yaw]))
            np.save(train / "l2e" / f"{fid}.npy", l32)
            v = train / "velodyne" / f"{fid}.bin"
            if not v.exists():
                os.symlink(ds.path("velodyne", fid).resolve(), v)
            calib = [ln for ln in ds.path("calib", fid).read_text().splitlines() if not ln.startswith("Tr_imu")]
            calib.append("Tr_imu_to_velo: " + " ".join(f"{x:.12e}" for x in imu.ravel()))
            (train / "calib" / f"{fid}.txt").write_text("\n".join(calib) + "\n")
            shutil.copyfile(ds.path("label_2", fid), train / "label_2" / f"{fid}.txt")
        tracks.append([int(f) for f in trav.frames])
    path = Path(dst) / "tracks.json"
    path.write_text(json.dumps(tracks))
    return path


def _stage(name, kwargs, queue):
    import resource

    from rote.data.importers import import_dataset
    from rote.method.ppscore_job import run_ppscore_job

    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # the interpreter and rote, before any work
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    cpu0 = ru0.ru_utime + ru0.ru_stime
    t0 = time.perf_counter()
    if name == "import":
        res = import_dataset("lyft-kitti", kwargs["src"], kwargs["out"], track_list=kwargs["tracks"], progress=False)
        info = {"scans": res.frames}
    else:
        res = run_ppscore_job(
            kwargs["out"],
            mode=name,
            output=f"bench_{name}",
            frames=kwargs.get("frames"),
            workers=kwargs.get("workers"),
            progress=False,
            report=False,
        )
        info = {"scans": len(res.scored), "dropped": len(res.dropped), "timings": res.timings}
    info["seconds"] = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_SELF)
    info["cpu_seconds"] = ru.ru_utime + ru.ru_stime - cpu0
    info["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    info["base_rss_mb"] = base
    queue.put(info)


def run_stage(name, **kwargs) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_stage, args=(name, kwargs, q))
    p.start()
    while True:
        try:
            info = q.get(timeout=5)
            break
        except Exception:  # queue.Empty: is the stage still running?
            if not p.is_alive():
                raise RuntimeError(f"stage {name!r} ended without a result (exit code {p.exitcode})") from None
    p.join()
    return info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--traversals", type=int, default=10)
    ap.add_argument("--route-length", type=float, default=400.0)
    ap.add_argument("--scan-interval", type=float, default=0.2, help="seconds between scans (0.2 s: ~2 m, as Lyft)")
    ap.add_argument("--data", default=None, help="folder for the simulated world (kept); default: a temp folder")
    ap.add_argument("--authors-scans", type=int, default=100, help="scans scored in authors mode (0 skips it)")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()

    from rote.data import KittiDataset
    from rote.method.ppscore_job import MAP_POINTS, MAP_TILE
    from rote.sim import get_preset, simulate

    tmp = tempfile.mkdtemp(prefix="rote-bench-import-")
    world = Path(args.data) if args.data else Path(tmp) / "world"
    try:
        load = os.getloadavg()[0]
        print(
            f"machine: {os.cpu_count()} CPU cores, load average {load:.1f} at the start"
            + ("  (figures taken under load)" if load > 0.5 else "")
        )
        t0 = time.perf_counter()
        preset = get_preset(
            "lyft-like", traversals=args.traversals, route_length=args.route_length, scan_interval=args.scan_interval
        )
        sim = simulate(world, preset, seed=0, workers=args.workers, progress=True)
        ds = KittiDataset(world)
        pts = np.mean([ds.path("velodyne", f).stat().st_size / 16 for f in ds.frame_ids])
        print(
            f"simulate: {sim.frames} scans, {len(ds.traversals)} drives, {pts:,.0f} points per scan, "
            f"{time.perf_counter() - t0:.0f} s (not part of the figures)"
        )
        src = Path(tmp) / "lyft-kitti"
        tracks = write_lyft_kitti(world, src)
        out = Path(tmp) / "imported"
        n = sim.frames

        cores = min(2, os.cpu_count() or 1)

        def show(name, info, scale):
            per = info["seconds"] / max(1, info["scans"])
            idle = info["cpu_seconds"] / cores  # the wall time of the same work on idle cores
            print(
                f"{name:<24}{info['scans']:>7}{info['seconds']:>9.1f}s{per * 1e3:>9.0f}ms{info['peak_rss_mb']:>9.0f}MB"
                f"{info['cpu_seconds']:>9.1f}s   {info['seconds'] * scale / 60:7.1f} min {idle * scale / 60:9.1f} min"
                f"   (load {os.getloadavg()[0]:.1f})",
                flush=True,
            )

        print(
            f"\n{'':<65}projected to Lyft train\n{'stage':<24}{'scans':>7}{'wall':>10}{'per scan':>11}{'peak RSS':>11}"
            f"{'CPU':>10}   {'(wall)':>11} {'(CPU / ' + str(cores) + ' cores)':>13}",
            flush=True,
        )
        imp = run_stage("import", src=str(src), out=str(out), tracks=str(tracks))
        show("import lyft-kitti", imp, LYFT_TRAIN_TRACK_SCANS / n)
        mp_ = run_stage("map", out=str(out), workers=args.workers)
        show("ppscore --mode map", mp_, LYFT_TRAIN_SCANS / n)
        au = None
        if args.authors_scans:
            ids = KittiDataset(out).frame_ids
            pick = np.unique(np.linspace(0, len(ids) - 1, min(args.authors_scans, len(ids))).round().astype(int))
            au = run_stage("authors", out=str(out), frames=[ids[i] for i in pick], workers=args.workers)
            show("ppscore --mode authors", au, LYFT_TRAIN_SCANS / max(1, au["scans"]))
        map_min = mp_["seconds"] * LYFT_TRAIN_SCANS / n / 60
        map_idle = mp_["cpu_seconds"] / cores * LYFT_TRAIN_SCANS / n / 60
        print(
            f"\nmap mode, projected to {LYFT_TRAIN_SCANS:,} scans: {map_min:.1f} min of wall time here, "
            f"{map_idle:.1f} min on {cores} idle cores (its CPU time / {cores}; "
            f"{'under' if map_idle < 30 else 'OVER'} the 30-minute target)"
        )
        grow = mp_["peak_rss_mb"] - mp_["base_rss_mb"]
        if n * pts <= MAP_POINTS:
            print(
                f"  its index holds every scan of the set: {grow:.0f} MB above the {mp_['base_rss_mb']:.0f} MB of the "
                f"process at {n:,} scans -> ~{(grow * LYFT_TRAIN_TRACK_SCANS / n + mp_['base_rss_mb']) / 1024:.1f} "
                f"GB peak for the {LYFT_TRAIN_TRACK_SCANS:,} scans of Lyft's train track list, were it not tiled"
            )
        else:
            print(
                f"  the set's {n * pts / 1e6:.0f} M points are over map mode's {MAP_POINTS / 1e6:.0f} M: "
                f"it scores tile by tile ({MAP_TILE:.0f} m squares of scan positions), so its peak memory "
                f"({grow:.0f} MB above the process's {mp_['base_rss_mb']:.0f} MB) follows the densest tile, not the "
                "number of scans"
            )
        if au is not None:
            print(
                f"authors' rule, projected to {LYFT_TRAIN_SCANS:,} scans: "
                f"{au['seconds'] * LYFT_TRAIN_SCANS / max(1, au['scans']) / 60:.1f} min of wall time here, "
                f"{au['cpu_seconds'] / cores * LYFT_TRAIN_SCANS / max(1, au['scans']) / 60:.1f} min on idle cores "
                f"({au['scans']} of {len(pick)} sampled scans scored, the rest dropped by the rule)"
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
