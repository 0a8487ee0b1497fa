"""`rote ppscore`: PP-scores of scans against repeated traversals."""

from __future__ import annotations

import time
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("ppscore", help="compute PP-scores (persistency priors)",
                              description="Compute PP-scores of scans against repeated traversals.")
    p.add_argument("--example", action="store_true",
                   help="run on a small synthetic street made on the fly (3 traversals, cars in one)")
    p.add_argument("--out", default="rote-out", help="output folder for the example's picture (default: rote-out)")
    p.add_argument("--radius", type=float, default=0.3, help="neighbourhood radius in metres (default 0.3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-threads", type=int, default=None)
    p.set_defaults(func=run)


def run(args) -> int:
    if not args.example:
        raise ValueError("give --example (dataset mode arrives with the built-in world)")
    return run_example(args)


def run_example(args) -> int:
    import numpy as np

    from ..example_scene import make_example_scene
    from ..metrics import auroc
    from ..ppscore import TraversalIndex
    from ..plots import save_bev_ppscore

    scene = make_example_scene(seed=args.seed)
    t0 = time.perf_counter()
    index = TraversalIndex(scene.traversals, args.radius, num_threads=args.num_threads)
    tau = index.ppscore(scene.scan, num_threads=args.num_threads)
    elapsed = time.perf_counter() - t0
    n_ref = sum(len(t) for t in scene.traversals)
    car, bg = tau[scene.scan_is_car], tau[~scene.scan_is_car]
    print(f"example street: {len(scene.traversals)} traversals ({n_ref:,} points), scan of {len(scene.scan):,} points, "
          f"r = {args.radius} m; PP-scores in {elapsed * 1e3:.1f} ms")
    print(f"  mean PP-score  car points {car.mean():.3f}   background {bg.mean():.3f}")
    print(f"  AUROC of 1 - PP-score for car vs. background points: {auroc(1.0 - tau, scene.scan_is_car):.4f}")
    print(f"  share of car points with PP-score < 0.5: {np.mean(car < 0.5):.3f}; "
          f"of background points > 0.5: {np.mean(bg > 0.5):.3f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png = save_bev_ppscore(out / "ppscore_example.png", scene.scan, tau, boxes=scene.car_boxes,
                           truth=scene.scan_is_car, title="PP-score, example street (cars in 1 of 3 traversals)")
    print(f"  wrote {png}")
    return 0
