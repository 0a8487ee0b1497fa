"""Probe: No Adaptation and Rote-DA with the source model trained from
another seed, the worlds of a finished demo run fixed
(docs/experiments/2026-12-18-training-seed-spread.md).

    python benchmarks/probe_training_seed.py --demo rote-out --train-seed 1 --out probe-seed1

Links the finished run's world stages (source, target, ppscore) into the
new folder's cache, replaces the detector config's ``train.seed``, and runs
the demo's own stages up to Rote-DA (source model, No Adaptation, Rote-DA);
prints their AP_BEV strict 0-80 m. Same preset and demo seed as the run
it reuses (default small, 0).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demo", type=Path, required=True, help="a finished `rote demo` folder (its cache is reused)")
    p.add_argument("--train-seed", type=int, required=True, help="the source model's training seed")
    p.add_argument("--out", type=Path, required=True, help="the probe's own demo folder")
    p.add_argument("--preset", default="small", help="the demo preset of the reused run (default small)")
    args = p.parse_args()

    import rote.apps.demo.stages as stages
    from rote.apps.demo import demo_settings, model_config, run_demo

    (args.out / "cache").mkdir(parents=True, exist_ok=True)
    for name in ("source", "target", "ppscore"):
        found = sorted((args.demo / "cache").glob(f"{name}-*"))
        if not found:
            raise SystemExit(f"{args.demo}: no finished {name} stage in its cache")
        link = args.out / "cache" / found[0].name
        if not link.exists():
            link.symlink_to(found[0].resolve(), target_is_directory=True)

    def seeded(settings):
        cfg = model_config(settings)
        cfg["train"]["seed"] = args.train_seed
        return cfg

    stages.model_config = seeded  # the stage graph builds the detector config through this name
    t = time.perf_counter()
    res = run_demo(args.out, demo_settings(args.preset), only=["adapt-rote-da"], progress=False, report=False)
    statuses = ", ".join(f"{name} {rec['status']}" for name, rec in res["stages"].items())
    print(f"stages: {statuses} ({time.perf_counter() - t:.0f} s)")
    for name, field in (("no_adaptation", "ap_bev_0_80"), ("adapt-rote-da", "ap_bev_0_80_last")):
        info = json.loads((args.out / "cache" / res["stages"][name]["folder"] / "stage.json").read_text())["info"]
        print(f"{name}: " + " / ".join(f"{c} {v:.1f}" for c, v in info[field].items()))


if __name__ == "__main__":
    main()
