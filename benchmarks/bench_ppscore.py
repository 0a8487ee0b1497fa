"""PP-scores: rote vs. the alternatives a user would otherwise use.

Workload (fixed seed): 5 traversals of about 1.5 M points each over a
160 m x 160 m street grid, a 120,000-point scan, r = 0.3 m. Times index
build and query for

* rote.compute_ppscore (voxel-hash grid, OpenMP), with the AVX2 build of
  its count loop where the CPU has it and with the baseline (SSE2) build,
* scipy.spatial.cKDTree, one tree per traversal, query_ball_point with
  return_length=True (what the authors' code does), workers=1 and -1,
* Open3D's open3d.core.nns.NearestNeighborSearch fixed-radius search,

checks that every method gives the same counts (SciPy counts distance <= r,
so it gets np.nextafter(r, 0)), and prints seconds, ratios and memory.
Every method is run --repeat times (default 3) and its fastest run is
reported: the first run of a process also pays one-off costs (the kernel
handing out fresh memory, thread start-up) that a job scoring thousands of
scans pays once.

    python benchmarks/bench_ppscore.py [--points 1500000] [--scan 120000] [--threads N] [--repeat 3]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from _workloads import street_traversals  # noqa: E402

import rote  # noqa: E402


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def cpu_timed(fn):
    """(result, wall seconds, CPU seconds of this process, all threads)."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def fastest(repeat, fn, total):
    """The result of the fastest of `repeat` calls of fn, by total(result)."""
    runs = [fn() for _ in range(max(1, repeat))]
    return min(runs, key=total)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_rote(travs, scan, r, threads):
    index, t_build = timed(lambda: rote.TraversalIndex(travs, r, num_threads=threads))
    counts, t_query = timed(lambda: index.counts(scan, num_threads=threads))
    tau, t_score = timed(lambda: index.ppscore(scan, num_threads=threads))
    _, t_total, cpu = cpu_timed(lambda: rote.compute_ppscore(scan, travs, r, num_threads=threads))
    return counts, tau, t_build, t_query, t_score, t_total, cpu, index.memory_bytes


def run_scipy(travs, scan, r, workers):
    from scipy.spatial import cKDTree

    r_incl = np.nextafter(np.float64(r), 0)  # cKDTree counts <= r; rote counts < r
    t_build = t_query = 0.0
    cols = []
    for t in travs:
        tree, dt = timed(lambda: cKDTree(t))
        t_build += dt
        c, dt = timed(lambda: tree.query_ball_point(scan, r_incl, return_length=True, workers=workers))
        t_query += dt
        cols.append(c)
        del tree
    return np.stack(cols, axis=1), t_build, t_query


def run_open3d(travs, scan, r):
    import open3d.core as o3c

    q = o3c.Tensor(scan)
    t_build = t_query = 0.0
    cols = []
    for t in travs:
        nns = o3c.nns.NearestNeighborSearch(o3c.Tensor(t))
        _, dt = timed(lambda: nns.fixed_radius_index(r))
        t_build += dt
        (idx, dist, splits), dt = timed(lambda: nns.fixed_radius_search(q, r, sort=False))
        t_query += dt
        splits = splits.numpy()
        d2 = dist.numpy()
        counts = np.diff(splits)
        # Drop any neighbour at or beyond r in float32 so that counts compare.
        far = d2 >= np.float32(r) * np.float32(r)
        if far.any():
            counts = counts - np.add.reduceat(far.astype(np.int64), splits[:-1]) * (counts > 0)
        cols.append(counts)
    return np.stack(cols, axis=1), t_build, t_query


def explain(travs, scan, r, qi, ti) -> str:
    """Where counts differ, the exact (float64) distances of the points
    involved: float32 distance arithmetic misjudges points within ~1e-7 r of
    the radius."""
    gaps = []
    for q, t in zip(qi[:20], ti[:20]):
        d = np.linalg.norm(travs[t].astype(np.float64) - scan[q].astype(np.float64), axis=1)
        gaps.append(np.min(np.abs(d - r)))
    return f"the points involved lie within {max(gaps):.1e} m of the radius (exact distance), a float32 rounding tie"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=1_500_000, help="points per traversal")
    ap.add_argument("--scan", type=int, default=120_000, help="points in the scan")
    ap.add_argument("--traversals", type=int, default=5)
    ap.add_argument("--radius", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=None, help="rote threads (default: all cores)")
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--repeat", type=int, default=3, help="runs per method; the fastest is reported")
    args = ap.parse_args()

    print(
        f"workload: {args.traversals} traversals x {args.points:,} points, scan {args.scan:,} points, "
        f"r = {args.radius} m, {os.cpu_count()} cores"
    )
    (travs, scan), dt = timed(lambda: street_traversals(args.traversals, args.points, scan_points=args.scan))
    n_ref = sum(len(t) for t in travs)
    input_bytes = sum(t.nbytes for t in travs)
    print(f"  generated in {dt:.1f} s; peak RSS after generation {peak_rss_mb():.0f} MB")

    rc, tau, rb, rq, rs, rt, rcpu, mem = fastest(
        args.repeat, lambda: run_rote(travs, scan, args.radius, args.threads), lambda run: run[5]
    )
    kernel = rote._core.band_count_kernel()
    rows = [(f"rote (grid, OpenMP, {kernel})", rb, rq, rt, rcpu)]
    if kernel != "baseline":  # the same index with the count loop's baseline (SSE2) build
        rote._core.set_band_count_kernel("baseline")
        try:
            base = fastest(args.repeat, lambda: run_rote(travs, scan, args.radius, args.threads), lambda run: run[5])
        finally:
            rote._core.set_band_count_kernel(kernel)
        assert np.array_equal(base[0], rc), "the count kernels disagree"
        rows.append(("rote (grid, OpenMP, baseline)", base[2], base[3], base[5], base[6]))
    print(f"  rote: counts in {rq:.3f} s, counts + PP-score in {rs:.3f} s; compute_ppscore end to end {rt:.3f} s")
    print(
        f"  rote index memory: {mem / 1e6:.1f} MB = {mem / n_ref:.2f} bytes per reference point "
        f"(input: {input_bytes / n_ref:.0f} bytes per point, not counted)"
    )

    results = {}
    for workers in (1, -1):
        (c, b, q), _, cpu = fastest(
            args.repeat,
            lambda: cpu_timed(lambda: run_scipy(travs, scan, args.radius, workers)),
            lambda run: run[0][1] + run[0][2],
        )
        results[f"scipy cKDTree workers={workers}"] = c
        rows.append((f"scipy cKDTree workers={workers}", b, q, b + q, cpu))
    if not args.skip_open3d:
        (c, b, q), _, cpu = fastest(
            args.repeat,
            lambda: cpu_timed(lambda: run_open3d(travs, scan, args.radius)),
            lambda run: run[0][1] + run[0][2],
        )
        results["open3d NearestNeighborSearch"] = c
        rows.append(("open3d NearestNeighborSearch", b, q, b + q, cpu))

    for name, c in results.items():
        if np.array_equal(c, rc):
            print(f"  counts identical to rote: {name}: yes")
            continue
        qi, ti = np.nonzero(c != rc)
        print(
            f"  counts identical to rote: {name}: NO, {len(qi)} of {c.size} differ; "
            f"{explain(travs, scan, args.radius, qi, ti)}"
        )

    print()
    print(
        f"{'method':32s} {'build s':>9s} {'query s':>9s} {'total s':>9s} {'total / rote':>13s} "
        f"{'CPU s':>8s} {'CPU / rote':>11s}"
    )
    for name, b, q, t, cpu in rows:
        print(f"{name:32s} {b:9.3f} {q:9.3f} {t:9.3f} {t / rt:12.1f}x {cpu:8.3f} {cpu / rcpu:10.1f}x")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"(load average {load:.1f} on {os.cpu_count()} cores during the run: on a busy machine the wall-time "
        "ratios of the multi-threaded methods shrink; CPU seconds are the work done)"
    )
    print(
        f"\n(rote total = compute_ppscore end to end: index build + counts + score; fastest of {args.repeat} runs "
        "for every method.) "
        f"Peak RSS of this process: {peak_rss_mb():.0f} MB"
    )
    scipy_total = next(t for name, _, _, t, _ in rows if name == "scipy cKDTree workers=1")
    print(
        f"A Lyft-sized target set (12,000 scans), each scored against a fresh index of this size: "
        f"rote {12000 * rt / 60:.0f} min, cKDTree (workers=1) {12000 * scipy_total / 3600:.1f} h."
    )


if __name__ == "__main__":
    main()
