"""The PP-score job on a two-node Ray cluster on this machine against the
local process pool: the same job, the same number of CPUs.

    python benchmarks/bench_ray_cluster.py                 # lyft-like world, 200 m route, every scan
    python benchmarks/bench_ray_cluster.py --data DIR      # reuse / keep the simulated world in DIR
    python benchmarks/bench_ray_cluster.py --scans 40      # an even sample of 40 scans

Simulates ``rote simulate --preset lyft-like --route-length 200`` (skipped
if DIR already holds it), starts a head and a worker node with ``ray start``
(one CPU each, tests/_ray_loopback.py), and runs ``rote ppscore --mode
window`` as a command, from an empty output folder each time:

* ``--backend process --workers 2`` (the local process pool);
* ``--backend ray --address HEAD`` (two Ray workers, one per node).

Prints each command's wall time (process start and, for Ray, joining the
cluster included; starting the cluster itself is timed apart), scans per
second, and whether the two runs' score files are the same bytes.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def _rote(*args, env=None) -> tuple:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "rote", *args], env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"rote {' '.join(args)} failed:\n{r.stderr[-3000:]}")
    return time.perf_counter() - t0, r.stdout


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", default=None, help="world folder (default: a temp folder, deleted)")
    ap.add_argument("--route-length", type=float, default=200.0)
    ap.add_argument("--scans", type=int, default=0, help="score an even sample of this many scans (0: all)")
    ap.add_argument("--nice", type=int, default=19, help="niceness of the Ray nodes (default 19)")
    args = ap.parse_args()

    from _ray_loopback import LoopbackCluster

    from rote.data import KittiDataset

    tmp = Path(tempfile.mkdtemp(prefix="rote-bench-ray-"))
    world = Path(args.data) if args.data else tmp / "world"
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    try:
        if not (world / "traversals.json").is_file():
            secs, _ = _rote(
                "simulate",
                "--preset",
                "lyft-like",
                "--route-length",
                str(args.route_length),
                "--out",
                str(world),
                "--no-progress",
                env=env,
            )
            print(f"simulated lyft-like, route {args.route_length:g} m in {secs:.1f} s -> {world}")
        ds = KittiDataset(world)
        frames = [f for f in ds.traversals.frames if f in ds]
        if args.scans and args.scans < len(frames):
            step = len(frames) / args.scans
            frames = [frames[int(i * step)] for i in range(args.scans)]
        (world / "ImageSets").mkdir(exist_ok=True)
        (world / "ImageSets" / "bench_ray.txt").write_text("".join(f"{f}\n" for f in frames))
        print(
            f"{len(ds.traversals)} traversals, {len(ds.traversals.frames)} scans; scoring {len(frames)} "
            f"(rote ppscore --mode window)"
        )

        outs = {}
        common = ["ppscore", str(world), "--mode", "window", "--split", "bench_ray", "--no-progress"]
        name = "ppscore_bench_pool"
        shutil.rmtree(world / name, ignore_errors=True)
        secs, _ = _rote(*common, "--output", name, "--backend", "process", "--workers", "2", env=env)
        outs["process"] = name
        print(f"  process pool, 2 workers:        {secs:7.1f} s  {len(frames) / secs:6.2f} scans/s")

        t0 = time.perf_counter()
        with LoopbackCluster(workers=1, cpus=1, nice=args.nice) as cluster:
            up = time.perf_counter() - t0
            name = "ppscore_bench_ray"
            shutil.rmtree(world / name, ignore_errors=True)
            secs, out = _rote(*common, "--output", name, "--backend", "ray", "--address", cluster.address, env=env)
            outs["ray"] = name
            where = next((line.strip() for line in out.splitlines() if "on Ray:" in line), "")
            print(
                f"  Ray, head + 1 worker node, 1 CPU each: {secs:7.1f} s  {len(frames) / secs:6.2f} scans/s  "
                f"({where}; starting the two nodes took {up:.1f} s)"
            )
        files = {k: {p.name: p.read_bytes() for p in sorted((world / v).glob("*.npy"))} for k, v in outs.items()}
        same = files["process"] == files["ray"]
        print(f"  {len(files['process'])} score files, identical: {same}")
        return 0 if same else 1
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
