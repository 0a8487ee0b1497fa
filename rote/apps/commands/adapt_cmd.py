"""`rote adapt`: self-training of a source detector on an unlabelled target domain."""

from __future__ import annotations


def register(subparsers) -> None:
    from rote.adapt import METHODS
    from rote.models.detectors import DETECTORS

    p = subparsers.add_parser(
        "adapt",
        help="adapt a detector to a target domain by self-training (Rote-DA, vanilla, ST3D)",
        description="Self-training (docs/method.md §5): each round predicts on the target train scans, makes "
        "pseudo-labels (rote-da: PO-F + FB-F, then FB-S in fine-tuning; vanilla: a score threshold; "
        "st3d: ST3D's memory bank), fine-tunes, and evaluates on the target val scans by depth range. "
        "Resumable per round. The detector (PointRCNN or PV-RCNN) is the source checkpoint's; "
        "PV-RCNN has no point classification stage, so its rote-da is PO-F + FB-F without FB-S. "
        "For Statistical Normalization, train the source model with "
        "`rote train --sn-target TARGET` and adapt that checkpoint.",
    )
    p.add_argument("--source-ckpt", required=True, help="source-domain checkpoint (model.pt of `rote train`)")
    p.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="load the checkpoint even if it holds more than tensors and plain data (torch.load with "
        "weights_only=False, which may run code the file holds: only for files you trust)",
    )
    p.add_argument("--target", required=True, help="target KITTI-layout dataset (with ppscore/ for rote-da)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--rounds", type=int, default=10, help="self-training rounds (default 10)")
    p.add_argument(
        "--detector",
        choices=sorted(DETECTORS),
        default=None,
        help="pointrcnn or pvrcnn; must match the source checkpoint (default: the checkpoint's)",
    )
    p.add_argument("--method", choices=METHODS, default="rote-da")
    p.add_argument("--no-fbf", action="store_true", help="rote-da without FB-F")
    p.add_argument("--no-pof", action="store_true", help="rote-da without PO-F")
    fbs = p.add_mutually_exclusive_group()
    fbs.add_argument(
        "--fbs",
        dest="fbs",
        action="store_const",
        const=True,
        default=None,
        help="rote-da with FB-S (the default for PointRCNN; an error for PV-RCNN)",
    )
    fbs.add_argument("--no-fbs", dest="fbs", action="store_const", const=False, help="rote-da without FB-S")
    p.add_argument(
        "--continue-weights",
        action="store_true",
        help="fine-tune from the previous round's model (default: from the source checkpoint)",
    )
    p.add_argument("--epochs-per-round", type=int, default=1)
    p.add_argument(
        "--lr",
        type=float,
        default=None,
        help="fine-tuning's maximum learning rate (default: the source checkpoint's train.lr)",
    )
    p.add_argument("--beta", type=float, default=0.333, help="PO-F beta (default 0.333)")
    p.add_argument("--percentile", type=float, default=20, help="FB-F percentile (default 20)")
    p.add_argument("--threshold", type=float, default=0.5, help="FB-F PP-score threshold (default 0.5)")
    p.add_argument("--score-threshold", type=float, default=0.6, help="vanilla: minimum detection score (default 0.6)")
    p.add_argument(
        "--source-dataset",
        default=None,
        help="labelled source dataset whose class rates set PO-F's caps (default: KITTI's train statistics)",
    )
    p.add_argument("--source-split", default="train", help="split of --source-dataset (default train)")
    p.add_argument("--train-split", default="train")
    p.add_argument("--val-split", default="val")
    p.add_argument(
        "--eval-rounds",
        choices=("all", "last"),
        default="all",
        help="evaluate every round on --val-split (default), or only the last one",
    )
    p.add_argument("--max-scans", type=int, default=None, help="use the first N target train scans only")
    p.add_argument("--device", default=None)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from rote.adapt import adapt, evaluated

    if args.epochs_per_round < 1:
        raise ValueError("--epochs-per-round must be positive")
    if args.lr is not None and not args.lr > 0:
        raise ValueError("--lr must be positive")
    if args.max_scans is not None and args.max_scans < 1:
        raise ValueError("--max-scans must be positive")
    counts = scenes = None
    if args.source_dataset:
        from rote.method.refine import source_statistics

        counts, scenes = source_statistics(args.source_dataset, args.source_split)
    records = adapt(
        args.source_ckpt,
        args.target,
        args.out,
        rounds=args.rounds,
        method=args.method,
        fbf=not args.no_fbf,
        pof=not args.no_pof,
        fbs=args.fbs,
        detector=args.detector,
        continue_weights=args.continue_weights,
        epochs_per_round=args.epochs_per_round,
        train_split=args.train_split,
        val_split=args.val_split,
        beta=args.beta,
        percentile=args.percentile,
        threshold=args.threshold,
        score_threshold=args.score_threshold,
        max_scans=args.max_scans,
        device=args.device,
        progress=not args.no_progress,
        source_counts=counts,
        source_scenes=scenes,
        lr=args.lr,
        trust_checkpoint=args.trust_checkpoint,
        eval_rounds=args.eval_rounds,
    )
    from rote.training import distributed

    reports = distributed.current_world().is_main  # under torchrun: rank 0 reports
    distributed.finish()
    if not reports:
        return 0
    print(
        "\nround  " + "  ".join(f"{c:>10}" for c in records[0]["ap_bev_r40_strict"]) + "   (AP_BEV R40 strict, 0-80 m)"
    )
    for rec in evaluated(records):
        aps = rec["ap_bev_r40_strict"]
        print(f"{rec['round']:>5}  " + "  ".join(f"{aps[c]['0-80']:>10.1f}" for c in aps))
    print(f"adapt: {len(records) - 1} rounds in {args.out} (rounds.png, log.jsonl)")
    return 0
