"""`rote refine`: detections -> pseudo-labels with FB-F and PO-F, and a report."""

from __future__ import annotations

import json
import shutil
from pathlib import Path


def register(subparsers) -> None:
    from rote.utils.parallel import add_backend_arguments

    p = subparsers.add_parser(
        "refine",
        help="refine detections into pseudo-labels (FB-F, PO-F)",
        description="Filter a detector's outputs on unlabeled target scans into pseudo-labels: Foreground/Background "
        "Filtering with the PP-scores of `rote ppscore` (FB-F) and Posterior Filtering with per-class "
        "caps from source-domain statistics (PO-F). Prints per-class counts after each step and, where "
        "the dataset has labels, the precision and recall of the pseudo-labels. Resumable: a killed run "
        "started again redoes only the unfinished scans.",
    )
    p.add_argument("--detections", required=True, help="detections: OpenPCDet result.pkl (or .npz)")
    p.add_argument("--dataset", required=True, help="KITTI-layout dataset with velodyne/ and ppscore/")
    p.add_argument("--out", required=True, help="pseudo-labels to write (.pkl in the result.pkl layout, or .npz)")
    p.add_argument("--no-fbf", action="store_true", help="skip FB-F")
    p.add_argument("--no-pof", action="store_true", help="skip PO-F")
    p.add_argument("--beta", type=float, default=0.333, help="PO-F cap tightness beta (default 0.333)")
    p.add_argument("--percentile", type=float, default=20.0, help="FB-F percentile alpha_FB (default 20)")
    p.add_argument("--threshold", type=float, default=0.5, help="FB-F threshold gamma_FB (default 0.5)")
    p.add_argument(
        "--order",
        choices=("independent", "sequential", "reference"),
        default="independent",
        help="independent: PO-F ranks all detections, keep boxes passing both (the authors' code, "
        "default; reference is its old name); sequential: PO-F ranks the boxes FB-F kept",
    )
    p.add_argument(
        "--assignment",
        choices=("all", "first"),
        default="all",
        help="FB-F points of overlapping boxes: all boxes see them (default) or only the "
        "highest-scoring one (the authors' code)",
    )
    p.add_argument(
        "--cap-rule",
        choices=("top-k", "threshold", "reference"),
        default="top-k",
        help="top-k: exactly k_c boxes, ties by scan order (default); threshold: score above the "
        "(k+1)-th score (the authors' code; reference is its old name)",
    )
    p.add_argument(
        "--source-stats",
        default=None,
        metavar="JSON",
        help='source statistics for the caps, e.g. \'{"scenes": 3712, "counts": {"Car": 14357}}\' or a '
        "JSON file (default: KITTI train)",
    )
    p.add_argument("--caps", default=None, metavar="JSON", help="explicit caps, e.g. '{\"Car\": 5000}'")
    p.add_argument("--ppscore-dir", default="ppscore", help="PP-score folder inside the dataset (default ppscore)")
    p.add_argument(
        "--missing-ppscore",
        choices=("drop", "keep", "error"),
        default="drop",
        help="scans without PP-scores: leave them out (default), keep them without FB-F, or fail",
    )
    p.add_argument("--metric", choices=("3d", "bev"), default="3d", help="IoU of the quality report (default 3d)")
    p.add_argument("--chunk-size", type=int, default=250, help="scans per task (default 250)")
    p.add_argument("--report-json", default=None, metavar="PATH", help="also write the report as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(p)
    p.set_defaults(func=run)


def _json_arg(text, what):
    if text is None:
        return None
    path = Path(text)
    try:
        raw = path.read_text() if path.is_file() else text
        return json.loads(raw)
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{what}: not valid JSON nor a JSON file ({exc})") from None


def run(args) -> int:
    from rote.data.detections import load_detections, save_detections
    from rote.method.refine import refine
    from rote.utils.atomic import atomic_write_text
    from rote.utils.lockfile import folder_lock

    out = Path(args.out)
    if out.suffix.lower() not in (".pkl", ".pickle", ".npz"):
        raise ValueError(f"--out must end in .pkl or .npz, got {out.name}")
    stats = _json_arg(args.source_stats, "--source-stats")
    source_counts = source_scenes = None
    if stats is not None:
        if not isinstance(stats, dict) or "counts" not in stats or "scenes" not in stats:
            raise ValueError('--source-stats needs {"scenes": N, "counts": {"Car": n, ...}}')
        source_counts, source_scenes = stats["counts"], stats["scenes"]
    caps = _json_arg(args.caps, "--caps")
    dets = load_detections(args.detections)
    work = out.parent / f".{out.name}.work"
    with folder_lock(work):  # one run per output: the lock sits in its folder of partial results
        for tmp in out.parent.glob(f".{out.name}.*.tmp"):  # left by a killed run: none other can be writing
            tmp.unlink(missing_ok=True)
        res = refine(
            dets,
            args.dataset,
            fbf=not args.no_fbf,
            pof=not args.no_pof,
            beta=args.beta,
            percentile=args.percentile,
            threshold=args.threshold,
            order=args.order,
            assignment=args.assignment,
            caps=caps,
            source_counts=source_counts,
            source_scenes=source_scenes,
            cap_rule=args.cap_rule,
            ppscore_dir=args.ppscore_dir,
            missing_ppscore=args.missing_ppscore,
            metric=args.metric,
            workers=args.workers,
            backend=args.backend,
            address=args.address,
            chunk_size=args.chunk_size,
            work_dir=work,
            progress=not args.no_progress,
        )
        save_detections(res, out)
        rep = res.report
        if args.report_json:
            atomic_write_text(args.report_json, rep.to_json() + "\n")
        shutil.rmtree(work, ignore_errors=True)  # the output is complete: partial results are no longer needed
    print(rep.table())
    resumed = rep.timings.get("chunks_resumed", 0)
    note = f" ({resumed} chunk(s) resumed from an earlier run)" if resumed else ""
    print(
        f"wrote {sum(len(d['name']) for d in res):,} pseudo-labels for {len(res):,} scans to {out} "
        f"in {rep.seconds:.1f} s{note}"
    )
    return 0
