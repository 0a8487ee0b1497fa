"""`rote simulate`: write a simulated multi-traversal dataset in the KITTI layout."""

from __future__ import annotations


def register(subparsers) -> None:
    from rote.sim.presets import WORLD_PRESETS

    p = subparsers.add_parser(
        "simulate",
        help="simulate repeated drives through a town and write a KITTI-layout dataset",
        description="Simulate T drives along a route through a procedural town with a LiDAR and write them in "
        "the KITTI layout (velodyne, label_2, calib) plus poses, point labels and traversals.json. "
        "Resumable: rerunning the same command completes an interrupted output.",
    )
    p.add_argument(
        "--preset",
        default="lyft-like",
        choices=sorted(WORLD_PRESETS),
        help="domain: sensor, car sizes, town and traffic (default lyft-like)",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--traversals", type=int, default=None, help="drives along the route (default: the preset's, 5)")
    p.add_argument(
        "--route-length", type=float, default=None, help="metres of route per drive (default: the preset's, 500)"
    )
    p.add_argument("--seed", type=int, default=0, help="world and traffic seed (default 0)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: the CPU count)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from rote.data import KittiDataset
    from rote.data.stats import dataset_stats, format_stats
    from rote.sim import simulate

    res = simulate(
        args.out,
        args.preset,
        seed=args.seed,
        traversals=args.traversals,
        route_length=args.route_length,
        workers=args.workers,
        progress=not args.no_progress,
    )
    note = f" ({res.skipped} already there)" if res.skipped else ""
    print(f"simulate {args.preset}: {res.frames} scans in {res.root}{note}; {res.seconds:.1f} s")
    sizes = {s: len((res.root / "ImageSets" / f"{s}.txt").read_text().split()) for s in ("train", "val")}
    print(f"  splits (disjoint parts of the route): train {sizes['train']} scans, val {sizes['val']} scans")
    stats = dataset_stats(KittiDataset(res.root))
    print(format_stats(stats))
    return 0
