"""Benchmark: peak memory of the PP-score job (``rote ppscore``), ``rote
refine`` and ``rote predict`` as the dataset grows, at about 500 and 5,000
scans (target: the larger set needs less than 10x the memory of the smaller).

Each dataset is ``rote simulate --preset lyft-like --traversals 5
--route-length L`` (about L scans: a scan every ~5 m of each drive), built
once into a cache folder with what the jobs read: the simulated noisy
detector's detections (rote.sim.noisy_detector), PP-scores for refine (the
first measured PP-score run's output, kept), an ``ImageSets/all.txt`` split
for predict and an untrained, slimmed PointRCNN ``small`` (see slim_config).

Every measurement runs the CLI in its own subprocess. Two figures: the peak
RSS of the largest process (``os.wait4``'s ``ru_maxrss``, as
``getrusage(RUSAGE_CHILDREN)`` reports it) and the peak of the summed
proportional set size (PSS) of the process and its children, sampled every
0.2 s (for refine's worker processes; shared pages counted once).

    nice -n 19 python benchmarks/bench_memory.py [--sizes 500 5000] [--cache /tmp/rote_bench_memory]
        [--jobs ppscore refine predict] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROTE = [sys.executable, "-m", "rote"]


# --------------------------------------------------------------------------- measuring


def _tree(pid: int) -> list:
    """`pid` and its descendants (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
    return out


def _pss_mb(pid: int) -> float:
    """Proportional set size of one process (its RSS where smaps_rollup is not readable)."""
    for name, key in (("smaps_rollup", "Pss:"), ("status", "VmRSS:")):
        try:
            for line in Path(f"/proc/{pid}/{name}").read_text().splitlines():
                if line.startswith(key):
                    return int(line.split()[1]) / 1024
        except OSError:
            continue
    return 0.0


def measure(cmd: list, log: Path) -> dict:
    """Run `cmd`; its wall time, the largest process's peak RSS and the peak summed PSS of its process tree."""
    t0 = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
        peak = {"tree_mb": 0.0}
        stop = threading.Event()

        def sample():
            while not stop.wait(0.2):
                peak["tree_mb"] = max(peak["tree_mb"], sum(_pss_mb(p) for p in _tree(proc.pid)))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        _, status, usage = os.wait4(proc.pid, 0)
        stop.set()
        sampler.join()
        proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(
            f"{' '.join(map(str, cmd))} failed ({proc.returncode}); see {log}:\n" + log.read_text()[-2000:]
        )
    return {"wall_s": time.perf_counter() - t0, "peak_rss_mb": usage.ru_maxrss / 1024, "tree_pss_mb": peak["tree_mb"]}


# --------------------------------------------------------------------------- the datasets


def _run(cmd: list) -> None:
    print("  $", " ".join(map(str, cmd)), flush=True)
    subprocess.run(cmd, check=True)


def build(cache: Path, route_length: int) -> Path:
    """The simulated dataset of 5 drives of `route_length` m, with detections
    and the split ``all`` (each made once, then reused)."""
    from rote.data import KittiDataset

    root = cache / f"lyft-like-5x{route_length}m"
    if not (root / "ImageSets" / "all.txt").is_file():
        _run(
            ROTE
            + [
                "simulate",
                "--preset",
                "lyft-like",
                "--traversals",
                "5",
                "--route-length",
                str(route_length),
                "--out",
                root,
                "--no-progress",
            ]
        )
        ds = KittiDataset(root)
        (root / "ImageSets" / "all.txt").write_text("".join(f + "\n" for f in ds.frame_ids))
    dets = root / "detections.pkl"
    if not dets.is_file():
        from rote.data.detections import save_detections
        from rote.sim.noisy_detector import NoisyDetector

        ds = KittiDataset(root)
        save_detections(NoisyDetector(seed=0).detect_all(ds), dets)
    return root


def slim_config() -> dict:
    """PointRCNN `small` (its input points, proposals and post-processing)
    with a backbone and RoI head shrunk so that 5,000 scans run in minutes on
    a CPU: what grows with the dataset is the same, the model's constant share smaller."""
    from rote.models import load_config

    cfg = load_config("small")
    m = cfg["model"]
    m["backbone"]["sa"] = [
        {"npoint": 256, "radii": [1.0], "nsamples": [16], "mlps": [[16, 32]]},
        {"npoint": 64, "radii": [2.0], "nsamples": [16], "mlps": [[32, 64]]},
    ]
    m["backbone"]["fp"] = [[32], [32]]
    m["point_head"].update(cls_fc=[32], reg_fc=[32])
    rh = m["roi_head"]
    rh.update(num_points=32, xyz_up=[16], cls_fc=[32], reg_fc=[32])
    rh["sa"] = [
        {"npoint": 8, "radius": 0.6, "nsample": 8, "mlp": [16, 32]},
        {"npoint": None, "radius": 100.0, "nsample": 8, "mlp": [32, 64]},
    ]
    return cfg


def checkpoint(cache: Path) -> Path:
    """An untrained slim PointRCNN (seed 0): random weights keep up to the
    config's 256 proposals a scan, an upper bound on what a trained model keeps."""
    path = cache / "pointrcnn_slim_untrained.pt"
    if not path.is_file():
        import torch

        from rote.models import PointRCNN
        from rote.training.trainer import save_checkpoint

        torch.manual_seed(0)
        save_checkpoint(path, PointRCNN(slim_config()).checkpoint())
    return path


def commands(root: Path, ckpt: Path, work: Path, workers: int) -> dict:
    w = ["--workers", str(workers)]
    return {
        "ppscore": ROTE + ["ppscore", root, "--output", "ppscore_bench", "--no-progress"] + w,
        "refine": ROTE
        + [
            "refine",
            "--detections",
            root / "detections.pkl",
            "--dataset",
            root,
            "--out",
            work / "pseudo_labels.pkl",
            "--no-progress",
        ]
        + w,
        "predict": ROTE
        + [
            "predict",
            "--ckpt",
            ckpt,
            "--dataset",
            root,
            "--split",
            "all",
            "--out",
            work / "predictions.pkl",
            "--device",
            "cpu",
            "--no-progress",
        ],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[500, 5000], help="metres per drive (~scans)")
    ap.add_argument("--cache", default="/tmp/rote_bench_memory", help="where the datasets are built and kept")
    ap.add_argument("--jobs", nargs="+", default=["ppscore", "refine", "predict"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    from rote.data import KittiDataset

    ckpt = checkpoint(cache)
    figures = {}
    for size in args.sizes:
        root = build(cache, size)
        scans = len(KittiDataset(root))
        work = cache / f"work-{size}"
        work.mkdir(exist_ok=True)
        for job, cmd in commands(root, ckpt, work, args.workers).items():
            if job not in args.jobs:
                continue
            if job == "refine" and not (root / "ppscore" / "report.json").is_file():
                _run(ROTE + ["ppscore", root, "--no-progress"])  # what refine reads
            shutil.rmtree(root / "ppscore_bench", ignore_errors=True)
            res = measure(cmd, work / f"{job}.log")
            if job == "ppscore" and not (root / "ppscore" / "report.json").is_file():
                shutil.rmtree(root / "ppscore", ignore_errors=True)
                (root / "ppscore_bench").rename(root / "ppscore")  # the same command's output: kept for refine
            shutil.rmtree(root / "ppscore_bench", ignore_errors=True)
            figures.setdefault(job, {})[scans] = res
            print(
                f"{job:8s} {scans:6,} scans: peak RSS {res['peak_rss_mb']:8.0f} MB (largest process), "
                f"{res['tree_pss_mb']:8.0f} MB (PSS of all its processes), {res['wall_s']:7.1f} s",
                flush=True,
            )
    print(
        f"\n{platform.node()}: {os.cpu_count()} CPUs, Python {platform.python_version()}, "
        f"load average {os.getloadavg()[0]:.1f}; --workers {args.workers}"
    )
    for job, by_size in figures.items():
        sizes = sorted(by_size)
        if len(sizes) > 1:
            lo, hi = by_size[sizes[0]], by_size[sizes[-1]]
            print(
                f"{job:8s} {sizes[-1] / sizes[0]:.1f}x the scans: {hi['peak_rss_mb'] / lo['peak_rss_mb']:.2f}x the "
                f"peak RSS, {hi['tree_pss_mb'] / lo['tree_pss_mb']:.2f}x the summed PSS (target < 10x)"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
