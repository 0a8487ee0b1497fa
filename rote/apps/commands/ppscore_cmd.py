"""`rote ppscore`: PP-scores of scans against repeated traversals."""

from __future__ import annotations

import time
from pathlib import Path


def register(subparsers) -> None:
    from rote.utils.parallel import add_backend_arguments

    p = subparsers.add_parser(
        "ppscore",
        help="compute PP-scores (persistency priors)",
        description="Compute the PP-score of every point of every scan of DATASET (KITTI layout with poses/ and "
        "traversals.json, e.g. from `rote simulate`) against the other traversals of the same place; "
        "writes DATASET/ppscore/NNNNNN.npy. Resumable: finished scans are skipped. With point_labels/ "
        "it reports the AUROC of 1 - PP-score for mobile objects vs. background.",
    )
    p.add_argument("dataset", nargs="?", help="dataset folder (KITTI layout)")
    # The groups in the order --help lists the options.
    _add_mode_options(p)
    _add_dataset_options(p)
    _add_window_options(p)
    add_backend_arguments(
        p, workers_help="scans in parallel: threads in map mode, workers in reference mode (default: CPU count)"
    )
    _add_display_options(p)
    _add_example_options(p)
    p.add_argument("--radius", type=float, default=0.3, help="neighbourhood radius in metres (default 0.3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--num-threads",
        type=int,
        default=None,
        help="threads per C++ call (default: 1 per scan worker; --example: every core)",
    )
    p.set_defaults(func=run)


def _add_mode_options(p) -> None:
    """Which frames a scan is counted against, and how neighbours are counted."""
    p.add_argument(
        "--mode",
        choices=("map", "window", "authors", "reference"),
        default="map",
        help="map: every traversal over its whole route in one index, built once (default, faster); "
        "window: rote's rule, frames 0-70 m ahead, one per 2 m travelled, re-aggregated for each "
        "scan (reference is its old name); authors: the neighbour scans exactly as the authors' "
        "code picks them (see --rule)",
    )
    p.add_argument(
        "--rule",
        choices=("auto", "lyft", "ithaca365"),
        default="auto",
        help="authors mode: whose selection (default: ithaca365 for sets imported from Ithaca365, else lyft)",
    )
    p.add_argument(
        "--radius-rule",
        choices=("lt", "le"),
        default=None,
        help="count neighbours strictly inside r (lt, rote) or within r (le, the authors' code); "
        "default le in authors mode, else lt",
    )
    p.add_argument(
        "--neighbours",
        metavar="FILE",
        default=None,
        help="authors mode: the neighbour scans of each frame from FILE (neighbours.json, e.g. from "
        "`rote import lyft-kitti --idx-info`) instead of the rule",
    )


def _add_dataset_options(p) -> None:
    """Which scans are scored and where the scores go."""
    p.add_argument(
        "--export",
        nargs=2,
        metavar=("KIND", "DIR"),
        default=None,
        help="'authors DIR': also write the scores where the authors' OpenPCDet fork reads them "
        "(NNNNNN.npy, or <sample_token>.npy for sets imported from tables)",
    )
    p.add_argument("--split", default=None, help="only the scans of ImageSets/SPLIT.txt (default: every scan)")
    p.add_argument("--output", default="ppscore", help="folder name inside the dataset (default ppscore)")


def _add_window_options(p) -> None:
    """Which other traversals count for a scan, and window mode's frames."""
    p.add_argument(
        "--match-distance",
        type=float,
        default=3.0,
        help="a traversal counts for a scan if one of its poses is this close, metres (default 3)",
    )
    p.add_argument("--horizon", type=float, default=70.0, help="reference mode: metres ahead (default 70)")
    p.add_argument("--step", type=float, default=2.0, help="reference mode: one frame every STEP metres (default 2)")


def _add_display_options(p) -> None:
    """The picture of one scan and the progress bars."""
    p.add_argument(
        "--plot",
        metavar="DIR",
        default=None,
        help="write a bird's-eye PNG of one scan coloured by PP-score next to its ground truth into DIR",
    )
    p.add_argument("--plot-frame", default=None, help="frame id to plot (default: a busy scan of the first traversal)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _add_example_options(p) -> None:
    """--example: a synthetic street instead of a dataset."""
    p.add_argument(
        "--example",
        action="store_true",
        help="run on a small synthetic street made on the fly (3 traversals, cars in one)",
    )
    p.add_argument("--out", default="rote-out", help="output folder for the example's picture (default: rote-out)")


def run(args) -> int:
    if args.example:
        if args.dataset:
            raise ValueError("give either DATASET or --example, not both")
        return run_example(args)
    if not args.dataset:
        raise ValueError("give a DATASET folder (or --example for a synthetic street)")
    return run_dataset(args)


def run_dataset(args) -> int:
    from rote.method.ppscore_job import format_report, run_ppscore_job

    if args.export and args.export[0] != "authors":
        raise ValueError(f"--export KIND DIR: the only KIND is 'authors', got {args.export[0]!r}")

    res = run_ppscore_job(
        args.dataset,
        mode=args.mode,
        radius=args.radius,
        split=args.split,
        output=args.output,
        match_distance=args.match_distance,
        horizon=args.horizon,
        step=args.step,
        workers=args.workers,
        num_threads=args.num_threads,
        progress=not args.no_progress,
        backend=args.backend,
        backend_options={"address": args.address} if args.address else None,
        rule=args.rule,
        radius_rule=args.radius_rule,
        neighbours=args.neighbours,
    )
    done = len(res.scored) - len(res.computed)
    print(
        f"ppscore ({res.mode} mode, r = {args.radius} m): {len(res.scored)} scans scored"
        f"{f' ({done} already done)' if done else ''} in {res.seconds:.1f} s -> {res.output}"
    )
    if res.nodes:
        print(f"  on Ray: {len(res.nodes)} scan(s) computed on {len(set(res.nodes.values()))} node(s)")
    if res.timings:
        # Timings end in "_s" (seconds); other entries are counts (map mode's tiles).
        parts = [f"{k[:-2]} {v:.1f} s" if k.endswith("_s") else f"{k} {v}" for k, v in res.timings.items()]
        print("  " + ", ".join(parts))
    if res.dropped and res.mode == "authors":
        print(
            f"  {len(res.dropped)} scan(s) not scored: fewer than 2 traversals qualify by the authors' rule, or "
            f"(Ithaca365) not a keyframe with a location token and accurate bestpos (first: {res.dropped[0]})"
        )
    elif res.dropped:
        print(
            f"  {len(res.dropped)} scan(s) dropped: fewer than 2 other traversals within "
            f"{args.match_distance} m (first: {res.dropped[0]})"
        )
    if res.report is not None:
        print(format_report(res.report))
    if args.export:
        from rote.data import KittiDataset
        from rote.method.authors_format import export_authors

        written, left = export_authors(KittiDataset(args.dataset, args.split), res.scored, args.output, args.export[1])
        print(
            f"  exported {len(written)} score files to {args.export[1]}"
            + (f" ({len(left)} scans without a sample token left out)" if left else "")
        )
    if args.plot:
        png = plot_scan(args.dataset, res, args.plot, args.plot_frame, args.output)
        print(f"  wrote {png}")
    return 0


def plot_scan(root, res, out_dir, frame_id=None, output="ppscore") -> Path:
    """Bird's-eye PNG of one scored scan: PP-score next to the mobile-object ground truth."""
    import numpy as np

    from rote.apps.plots import save_bev_ppscore
    from rote.data import KittiDataset
    from rote.eval.auroc import auroc
    from rote.method.ppscore_job import instance_groups

    ds = KittiDataset(root)
    if not res.scored:
        raise ValueError("no scan was scored, nothing to plot")
    if frame_id is None:
        frame_id = _busy_scan(ds, res.scored)
    if frame_id not in res.scored:
        raise ValueError(f"frame {frame_id} has no PP-scores (scored: {res.scored[0]} ... {res.scored[-1]})")
    pts = ds.points(frame_id)
    tau = ds.ppscore(frame_id, output)
    truth = None
    title = f"PP-score, scan {frame_id}"
    if ds.has("point_labels"):
        cls, inst = ds.point_labels(frame_id)
        truth = (cls >= 10) & ~np.isin(inst, list(instance_groups(ds)["persistent"]))
        bg = (cls > 0) & (cls < 10)
        sel = truth | bg
        if truth.any() and bg.any():
            title += f" (AUROC {auroc(1 - tau[sel], truth[sel]):.3f})"
    near = np.hypot(pts[:, 0], pts[:, 1]) < 50
    boxes = None
    if ds.path("label_2", frame_id).is_file():
        boxes = ds.boxes(frame_id)[0]
        boxes = boxes[np.hypot(boxes[:, 0], boxes[:, 1]) < 50]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return save_bev_ppscore(
        out / f"ppscore_{frame_id}.png",
        pts[near],
        tau[near],
        boxes=boxes,
        truth=None if truth is None else truth[near],
        title=title,
    )


def _busy_scan(ds, scored) -> str:
    """Among some scans of the first traversal, the one with the most object points."""

    travs = ds.traversals
    first = [f for f in travs[0].frames if f in set(scored)] if travs is not None else []
    cands = first or list(scored)
    cands = cands[len(cands) // 4 : max(len(cands) // 4 + 1, 3 * len(cands) // 4)][::3] or cands[:1]
    if not ds.has("point_labels"):
        return cands[len(cands) // 2]
    return max(cands, key=lambda f: int((ds.point_labels(f)[0] >= 10).sum()))


def run_example(args) -> int:
    import numpy as np

    from rote.apps.plots import save_bev_ppscore
    from rote.eval.auroc import auroc
    from rote.geometry.ppscore import TraversalIndex
    from rote.sim.example_scene import make_example_scene

    scene = make_example_scene(seed=args.seed)
    t0 = time.perf_counter()
    index = TraversalIndex(scene.traversals, args.radius, num_threads=args.num_threads)
    tau = index.ppscore(scene.scan, num_threads=args.num_threads)
    elapsed = time.perf_counter() - t0
    n_ref = sum(len(t) for t in scene.traversals)
    car, bg = tau[scene.scan_is_car], tau[~scene.scan_is_car]
    print(
        f"example street: {len(scene.traversals)} traversals ({n_ref:,} points), scan of {len(scene.scan):,} points, "
        f"r = {args.radius} m; PP-scores in {elapsed * 1e3:.1f} ms"
    )
    print(f"  mean PP-score  car points {car.mean():.3f}   background {bg.mean():.3f}")
    print(f"  AUROC of 1 - PP-score for car vs. background points: {auroc(1.0 - tau, scene.scan_is_car):.4f}")
    print(
        f"  share of car points with PP-score < 0.5: {np.mean(car < 0.5):.3f}; "
        f"of background points > 0.5: {np.mean(bg > 0.5):.3f}"
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    png = save_bev_ppscore(
        out / "ppscore_example.png",
        scene.scan,
        tau,
        boxes=scene.car_boxes,
        truth=scene.scan_is_car,
        title="PP-score, example street (cars in 1 of 3 traversals)",
    )
    print(f"  wrote {png}")
    return 0
