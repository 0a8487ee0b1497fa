"""`rote diagnose size`: does a checkpoint measure box sizes or return a class prior?"""

from __future__ import annotations

import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "diagnose",
        help="diagnostics of a trained detector (size: does it measure box sizes?)",
        description="size: for every labelled object that the camera's view leaves whole, per class and depth "
        "bin, the true length and width against the predicted ones with the true box as RoI and of "
        "the matched detection (mean +- std, correlation), and the length ratio when the object's "
        "points are stretched x1.2 along its length (1.2 for a head that measures extent, 1.0 for "
        "one that returns a prior). PointRCNN checkpoints.",
    )
    p.add_argument("what", choices=("size",), help="the diagnostic")
    p.add_argument("ckpt", help="a PointRCNN checkpoint (rote train's model.pt)")
    p.add_argument("dataset", help="a KITTI-layout dataset with labels (label_2)")
    p.add_argument("--split", default="val", help="split of the dataset (default val)")
    p.add_argument("--json", metavar="OUT", help="also write every number as JSON to OUT")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from rote.apps.diagnose import diagnose_size, format_size_table
    from rote.utils.atomic import atomic_write_text

    summary = diagnose_size(args.ckpt, args.dataset, split=args.split, progress=not args.no_progress)
    print(format_size_table(summary, f"Box sizes of {args.ckpt} on {args.dataset} ({args.split})"))
    if args.json:
        atomic_write_text(args.json, json.dumps(summary, indent=1))
    return 0
