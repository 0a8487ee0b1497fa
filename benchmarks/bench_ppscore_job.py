"""The PP-score job on the built-in world: time and quality, map vs. reference mode.

    python benchmarks/bench_ppscore_job.py                 # default lyft-like world (5 traversals, ~500 scans)
    python benchmarks/bench_ppscore_job.py --data DIR      # reuse / keep the simulated world in DIR
    python benchmarks/bench_ppscore_job.py --reference-scans 0   # map mode only
    python benchmarks/bench_ppscore_job.py --route-length 150 --scan-interval 0.2 --reference-scans 60
                                                           # Lyft-like 2 m scan spacing

Simulates the world (timed; skipped if DIR already holds it), runs the map
mode on every scan, the reference mode on every scan (or on an even sample
of --reference-scans of them), and prints wall times, the AUROC of
1 - PP-score for mobile-object points vs. background, and how the two
modes' scores differ on the scans both scored. Each run starts from empty
output folders, so the times are for a full job.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rote.data import KittiDataset  # noqa: E402
from rote.method.ppscore_job import run_ppscore_job, score_report  # noqa: E402
from rote.sim import simulate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="lyft-like")
    ap.add_argument("--traversals", type=int, default=None)
    ap.add_argument("--route-length", type=float, default=None)
    ap.add_argument(
        "--scan-interval",
        type=float,
        default=None,
        help="seconds between stored scans (default: the preset's 0.5 s, 4-6 m apart; 0.2 s gives Lyft's 2 m spacing)",
    )
    ap.add_argument("--data", default=None, help="folder for the simulated world (kept); default: a temp folder")
    ap.add_argument(
        "--reference-scans",
        type=int,
        default=None,
        help="score this many scans (evenly spread) in reference mode; default all, 0 skips it",
    )
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()

    tmp = None
    if args.data is None:
        tmp = tempfile.mkdtemp(prefix="rote-bench-")
        root = Path(tmp) / args.preset
    else:
        root = Path(args.data)
    try:
        print(f"machine: {os.cpu_count()} CPU cores")
        t0 = time.perf_counter()
        extra = {} if args.scan_interval is None else {"scan_interval": args.scan_interval}
        sim = simulate(
            root,
            args.preset,
            traversals=args.traversals,
            route_length=args.route_length,
            workers=args.workers,
            progress=True,
            **extra,
        )
        sim_s = time.perf_counter() - t0
        ds = KittiDataset(root)
        n_pts = np.mean([ds.path("velodyne", f).stat().st_size / 16 for f in ds.frame_ids])
        print(
            f"simulate {args.preset}: {sim.frames} scans ({len(ds.traversals)} traversals, {n_pts:,.0f} points "
            f"per scan) in {sim_s:.1f} s" + (f" ({sim.skipped} were already there)" if sim.skipped else "")
        )

        results = {}
        for mode, output in (("map", "bench_map"), ("window", "bench_ref")):
            frames = None
            if mode == "window":
                if args.reference_scans == 0:
                    continue
                if args.reference_scans is not None and args.reference_scans < sim.frames:
                    pick = np.linspace(0, sim.frames - 1, args.reference_scans).round().astype(int)
                    frames = [ds.frame_ids[i] for i in np.unique(pick)]
            shutil.rmtree(ds.data_dir / output, ignore_errors=True)
            t0 = time.perf_counter()
            res = run_ppscore_job(
                root, mode=mode, output=output, frames=frames, workers=args.workers, progress=True, report=False
            )
            job_s = time.perf_counter() - t0
            rep = score_report(ds, res.scored, output=output)
            results[mode] = res
            per_scan = job_s / max(1, len(res.scored))
            parts = ", ".join(f"{k.replace('_s', '')} {v:.1f} s" for k, v in res.timings.items())
            print(
                f"ppscore --mode {mode}: {len(res.scored)} scans in {job_s:.1f} s ({per_scan * 1e3:.0f} ms/scan; "
                f"{parts}); {len(res.dropped)} dropped"
            )
            line = f"  AUROC mobile vs. background {rep['mobile']['auroc']:.4f}"
            for name in ("Car", "Pedestrian", "Cyclist", "Car:moving", "Car:parked", "Car:persistent"):
                if name in rep["classes"] and rep["classes"][name]["auroc"] is not None:
                    line += f" | {name} {rep['classes'][name]['auroc']:.3f}"
            print(line)
            print(f"  mean tau: mobile {rep['mobile']['mean_tau']:.3f}, background {rep['background_mean_tau']:.3f}")

        if "window" in results:
            common = sorted(set(results["map"].scored) & set(results["window"].scored))
            a = np.concatenate([ds.ppscore(f, "bench_map") for f in common])
            b = np.concatenate([ds.ppscore(f, "bench_ref") for f in common])
            d = a - b
            t_map = results["map"].seconds / max(1, len(results["map"].scored))
            t_ref = results["window"].seconds / max(1, len(results["window"].scored))
            print(
                f"map vs. reference on {len(common)} common scans ({len(a):,} points): mean tau {a.mean():.3f} vs "
                f"{b.mean():.3f}; mean |diff| {np.abs(d).mean():.3f}; |diff| > 0.2 for {np.mean(np.abs(d) > 0.2):.1%} "
                f"of points; correlation {np.corrcoef(a, b)[0, 1]:.3f}"
            )
            print(
                f"  per scan: map {t_map * 1e3:.0f} ms, reference {t_ref * 1e3:.0f} ms "
                f"(map is {t_ref / t_map:.1f}x faster)"
            )
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
