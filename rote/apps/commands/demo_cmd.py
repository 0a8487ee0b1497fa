"""`rote demo`: the paper's experiment end to end on the built-in worlds."""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    from rote.apps.demo import ADAPT_RUNS, DEMO_PRESETS

    p = subparsers.add_parser(
        "demo",
        help="reproduce the paper's experiment on the built-in worlds, with a report",
        description="Simulates a labelled source world (kitti-like) and an unlabelled target world with repeated "
        "traversals (lyft-like), computes PP-scores, trains PointRCNN on the source, evaluates it on the "
        "target (No Adaptation) next to a target-trained model (In Domain) and Statistical "
        "Normalization, self-trains with Rote-DA, vanilla self-training and ST3D (with --ablation also "
        "the ablation variants), and writes DIR/report.md with figures. Every stage is cached under DIR/cache/ by a "
        "hash of its settings: a rerun reuses finished stages and resumes an interrupted one; a changed "
        "setting recomputes only the stages that depend on it.",
    )
    p.add_argument(
        "--preset",
        default="small",
        metavar="|".join(DEMO_PRESETS) + "|FILE",
        help="small: a 2-core CPU in about 20 minutes (default); full: the paper's detector and the "
        "presets' default worlds (a GPU); or a YAML file of one's own (base: small or full, and the "
        "settings it changes; docs/demo.md)",
    )
    p.add_argument("--out", default="rote-out", help="output folder (default rote-out)")
    p.add_argument("--rounds", type=int, default=None, help="self-training rounds (default: the preset's)")
    p.add_argument("--seed", type=int, default=None, help="seed of the worlds and of training (default 0)")
    p.add_argument(
        "--ablation",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also the ablation rows (Table 3: PO-F, FB-F + FB-S, PO-F + FB-S, PO-F + FB-F self-training; "
        "default: on in full, off in small, where they add ~5 minutes on 2 cores)",
    )
    p.add_argument("--skip-ablation", dest="ablation", action="store_false", help=argparse.SUPPRESS)  # old name
    p.add_argument(
        "--pvrcnn",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also PV-RCNN: trained on the source, No Adaptation, Rote-DA (PO-F + FB-F) and vanilla "
        "self-training rows (default: on in full, off in small, where it adds ~25 minutes on 2 cores)",
    )
    p.add_argument(
        "--stages",
        default=None,
        metavar="NAME,...",
        help="run only these stages (and what they need); no report unless every stage is done. "
        "Stages: source, target, ppscore, source_model, source_val, no_adaptation, in_domain, sn, "
        + ", ".join(f"adapt-{r}" for r in ADAPT_RUNS)
        + "; with --pvrcnn also pvrcnn_source_model, pvrcnn_no_adaptation, pvrcnn_adapt-<run>",
    )
    p.add_argument(
        "--redo", default=None, metavar="NAME,...", help="delete these stages' cached results and compute them again"
    )
    p.add_argument("--device", default=None, help="torch device (default cuda if available, else cpu)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def _names(text):
    return [n.strip() for n in text.split(",") if n.strip()] if text else []


def settings_of(args) -> dict:
    """The demo settings of parsed command-line arguments: the preset's, with the flags' overrides."""
    from rote.apps.demo import ADAPT_RUNS, MAIN_RUNS, demo_settings

    overrides = {}
    if args.rounds is not None:
        overrides["rounds"] = args.rounds
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.ablation is not None:
        overrides["runs"] = list(ADAPT_RUNS) if args.ablation else list(MAIN_RUNS)
    if args.pvrcnn is not None:
        overrides["pvrcnn_runs"] = ["rote-da", "vanilla"] if args.pvrcnn else []
    return demo_settings(args.preset, **overrides)


def run(args) -> int:
    from rote.apps.demo import run_demo

    settings = settings_of(args)
    res = run_demo(
        args.out,
        settings,
        only=_names(args.stages) or None,
        redo=_names(args.redo),
        device=args.device,
        progress=not args.no_progress,
    )
    ran = sum(r["status"] == "ran" for r in res["stages"].values())
    print(
        f"demo: {len(res['stages'])} stages ({ran} computed, {len(res['stages']) - ran} reused) in {args.out}"
        + (f"; report {res['report']}" if res["report"] else "")
    )
    return 0
