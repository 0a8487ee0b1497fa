"""Benchmark: refine 12,000 scans (the size of Lyft's train split) with 50
detections each -- FB-F on every scan's points and PP-scores, PO-F over the
whole set, the quality report against the labels -- on the process pool.

The scans are a pool of simulated lyft-like scans (default azimuth
resolution) with their PP-scores, hard-linked under 12,000 frame ids, so the
files are real and read from disk (page cache) without 12,000 simulations.
Detections: the simulated noisy detector, topped up with extra boxes to 50
per scan. Prints the time. Target: under 30 s on the 2-core machine.

    python benchmarks/bench_refine.py [--scans 12000] [--workers N] [--keep DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def build(root: Path, scans: int, per_scan: int) -> list:
    from rote.data import KittiDataset
    from rote.method.ppscore_job import run_ppscore_job
    from rote.sim import simulate
    from rote.sim.noisy_detector import NoisyDetector

    pool = root / "pool"
    simulate(pool, "lyft-like", traversals=3, route_length=100, workers=2, progress=False)
    run_ppscore_job(pool, progress=False, report=False)
    pds = KittiDataset(pool)
    scored = [f for f in pds.frame_ids if pds.path("ppscore", f).is_file()]
    base = {f: NoisyDetector(seed=0).detect(pds, f) for f in scored}
    data = root / "data"
    for kind, ext in (("velodyne", ".bin"), ("ppscore", ".npy"), ("label_2", ".txt"), ("calib", ".txt")):
        (data / kind).mkdir(parents=True)
    rng = np.random.default_rng(0)
    dets = []
    for i in range(scans):
        src = scored[i % len(scored)]
        fid = f"{i:06d}"
        for kind, ext in (("velodyne", ".bin"), ("ppscore", ".npy"), ("label_2", ".txt"), ("calib", ".txt")):
            os.link(pool / kind / f"{src}{ext}", data / kind / f"{fid}{ext}")
        d = base[src]
        n_extra = max(0, per_scan - len(d["name"]))
        take = np.arange(len(d["name"]))[:per_scan]
        boxes = np.concatenate(
            [
                d["boxes_lidar"][take],
                np.column_stack(
                    [
                        rng.uniform(0, 70, n_extra),
                        rng.uniform(-30, 30, n_extra),
                        rng.uniform(-1.5, -0.5, n_extra),
                        np.full(n_extra, 4.5),
                        np.full(n_extra, 1.9),
                        np.full(n_extra, 1.7),
                        rng.uniform(-np.pi, np.pi, n_extra),
                    ]
                ).astype(np.float32),
            ]
        )
        names = np.concatenate([d["name"][take], rng.choice(["Car", "Pedestrian", "Cyclist"], n_extra)])
        scores = np.concatenate([d["score"][take], rng.random(n_extra).astype(np.float32)])
        dets.append({"frame_id": fid, "name": names, "score": scores, "boxes_lidar": boxes})
    points = np.mean([len(pds.points(f)) for f in scored[:20]])
    print(
        f"built {scans:,} scans ({len(scored)} distinct simulated lyft-like scans, ~{points:,.0f} points each), "
        f"{sum(len(d['name']) for d in dets):,} detections"
    )
    return dets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scans", type=int, default=12000)
    ap.add_argument("--per-scan", type=int, default=50)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--keep", default=None, help="build the data here and keep it")
    args = ap.parse_args()
    from rote.method.refine import refine

    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_refine_"))
    try:
        t = time.perf_counter()
        dets = build(tmp, args.scans, args.per_scan)
        print(f"setup {time.perf_counter() - t:.1f} s (not timed below)")
        # Warm the page cache once, as a second run on real data would find it.
        for kind in ("velodyne", "ppscore"):
            for p in (tmp / "data" / kind).iterdir():
                p.read_bytes()
        import resource

        def cpu():
            a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
            return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime

        t, c = time.perf_counter(), cpu()
        res = refine(dets, tmp / "data", workers=args.workers, progress=False)
        elapsed, cpu_s = time.perf_counter() - t, cpu() - c
        rep = res.report
        print(rep.table())
        print(
            f"refine: {rep.scans:,} scans x {args.per_scan} detections in {elapsed:.1f} s "
            f"(per-scan stage {rep.timings['scans_s']:.1f} s on {args.workers or os.cpu_count()} workers; "
            f"target < 30 s); CPU time {cpu_s:.1f} s (workers included), load average now "
            f"{os.getloadavg()[0]:.1f}"
        )
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
