"""`rote eval`: KITTI-metric or distance-matched AP of detections against ground truth."""

from __future__ import annotations

import json
import os
import time


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "eval",
        help="evaluate detections (KITTI-metric AP, by depth range, or distance-matched AP)",
        description="Evaluate detections against KITTI-layout ground truth and print a table. "
        "Scans are paired by frame id: those of the result file, or every ground-truth file "
        "when --det is a label directory (which must then hold a file for each).",
    )
    p.add_argument("--gt", required=True, help="ground truth: a KITTI label_2 directory (or an OpenPCDet info .pkl)")
    p.add_argument(
        "--det",
        required=True,
        help="detections: an OpenPCDet result.pkl or a KITTI-format label directory "
        "(16 fields per line, the last one the score)",
    )
    p.add_argument(
        "--by-range", action="store_true", help="KITTI metric broken down by depth (camera z) instead of by difficulty"
    )
    p.add_argument(
        "--metric",
        choices=("kitti", "distance"),
        default="kitti",
        help="kitti (IoU-matched AP, default) or distance (nuScenes-style centre-distance AP, by range)",
    )
    p.add_argument(
        "--classes", default="Car,Pedestrian,Cyclist", help="comma-separated (default Car,Pedestrian,Cyclist)"
    )
    p.add_argument(
        "--ranges", default="0-30,30-50,50-80,0-80", help="depth ranges in metres (default 0-30,30-50,50-80,0-80)"
    )
    p.add_argument(
        "--convention",
        choices=("remove", "ignore"),
        default="remove",
        help="by-range convention: remove out-of-range boxes (Rote-DA, default) or ignore them (Wang et al.)",
    )
    p.add_argument("--split", help="file of frame ids (one per line) to restrict the evaluation to")
    p.add_argument("--recall-points", default="40", choices=("11", "40", "both"), help="rows to print (default 40)")
    p.add_argument("--format", choices=("text", "markdown", "latex"), default="text", help="table format")
    p.add_argument("--json", metavar="OUT", help="also write every number as JSON to OUT")
    p.add_argument("--num-threads", type=int, default=None)
    p.set_defaults(func=run)


def _parse_ranges(text: str):
    ranges = []
    for part in text.split(","):
        try:
            lo, hi = part.split("-")
            ranges.append((float(lo), float(hi)))
        except ValueError:
            raise ValueError(f"--ranges: cannot read {part!r}; write ranges like 0-30,30-50") from None
    return ranges


def _frame_ids(annos, what):
    missing = [i for i, a in enumerate(annos) if "frame_id" not in a]
    if missing:
        raise ValueError(f"{what}: entry {missing[0]} has no frame_id, so it cannot be matched")
    return [a["frame_id"] for a in annos]


def _load(args):
    from rote.eval import annotations as io

    ids = io.read_split(args.split) if args.split else None
    if os.path.isdir(args.det):
        gt = io.read_annos(args.gt, ids)
        return gt, io.read_label_dir(args.det, _frame_ids(gt, args.gt))
    det = io.read_annos(args.det, ids)
    if os.path.isdir(args.gt):
        return io.read_label_dir(args.gt, _frame_ids(det, args.det)), det
    return io.align(io.read_annos(args.gt), det, gt_name=args.gt, dt_name=args.det)


def run(args) -> int:
    from rote.eval import annotations as io
    from rote.eval import distance, kitti

    classes = [c.strip() for c in args.classes.split(",") if c.strip()]
    ranges = _parse_ranges(args.ranges)
    t0 = time.perf_counter()
    gt, det = _load(args)
    t_read = time.perf_counter() - t0
    if args.metric == "distance":
        # Both sides from their camera-frame fields, so that they share one
        # frame (the camera as the sensor) whatever else the files hold.
        gt = [dict(a, boxes_lidar=io.camera_to_lidar_approx(a)) for a in gt]
        det = [dict(a, boxes_lidar=io.camera_to_lidar_approx(a)) for a in det]
        result = distance.evaluate(gt, det, classes, ranges=ranges, num_threads=args.num_threads)
        table = result.table(fmt=args.format)
    else:
        if args.by_range:
            result = kitti.evaluate_by_range(
                gt, det, classes, ranges=ranges, convention=args.convention, num_threads=args.num_threads
            )
        else:
            result = kitti.evaluate(gt, det, classes, num_threads=args.num_threads)
        rps = (11, 40) if args.recall_points == "both" else (int(args.recall_points),)
        table = result.table(recall_points=rps, fmt=args.format)
    elapsed = time.perf_counter() - t0 - t_read
    print(table)
    print(
        f"\n{len(gt)} scans, {sum(len(a['name']) for a in gt)} ground-truth boxes, "
        f"{sum(len(a['name']) for a in det)} detections; read in {t_read:.2f} s, evaluated in {elapsed:.2f} s"
    )
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(result.to_dict(), f, indent=2)
        print(f"wrote {args.json}")
    return 0
