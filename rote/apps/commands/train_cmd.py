"""`rote train`: train PointRCNN or PV-RCNN on a KITTI-layout dataset."""

from __future__ import annotations


def register(subparsers) -> None:
    from rote.models.detectors import DETECTORS

    p = subparsers.add_parser(
        "train",
        help="train a PointRCNN or PV-RCNN detector (resumable; CUDA when available)",
        description="Train PointRCNN (default) or PV-RCNN (--detector pvrcnn) with Adam and a one-cycle "
        "schedule on the labelled scans of a KITTI-layout dataset. A checkpoint is written after "
        "every epoch; rerunning the same command resumes from the last one. The run folder gets "
        "config.yaml, log.jsonl, losses.png and model.pt. Data parallel on several processes: "
        "torchrun --nproc_per_node N -m rote train ... (train.batch_size is then per process; "
        "docs/scale.md).",
    )
    p.add_argument(
        "--detector",
        choices=sorted(DETECTORS),
        default=None,
        help="pointrcnn or pvrcnn (default: the --init checkpoint's or the --config file's, else pointrcnn)",
    )
    p.add_argument(
        "--config",
        default=None,
        help="the detector's 'small', 'paper' or a YAML file (default small; with --init, the checkpoint's)",
    )
    p.add_argument("--dataset", required=True, help="KITTI-layout dataset folder")
    p.add_argument("--split", default="train", help="ImageSets split to train on (default train)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--epochs", type=int, default=None, help="override train.epochs of the config")
    p.add_argument("--init", default=None, help="start from the weights of this checkpoint (fine-tuning)")
    p.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="load --init (and the run's epoch checkpoints on resume) even if they hold more than "
        "tensors and plain data (torch.load with weights_only=False, which may run code the file "
        "holds: only for files you trust)",
    )
    p.add_argument(
        "--fbs", action="store_true", help="FB-S: pass point targets through the PP-scores (ppscore/; PointRCNN only)"
    )
    p.add_argument(
        "--sn-target",
        default=None,
        metavar="DIR",
        help="Statistical Normalization: scale the source cars to the mean Car size of this "
        "dataset's labels (split train)",
    )
    p.add_argument("--max-scans", type=int, default=None, help="train on the first N scans of the split only")
    p.add_argument(
        "--device",
        default=None,
        help="torch device (default cuda if available, else cpu; under torchrun each process's own GPU)",
    )
    p.add_argument(
        "--sync-bn",
        action="store_true",
        help="under torchrun on GPUs: BatchNorm statistics over the global batch (SyncBatchNorm)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from rote.data import KittiDataset
    from rote.training import distributed, train

    ds = KittiDataset(args.dataset, args.split)
    ids = None
    if args.max_scans is not None:
        if args.max_scans < 1:
            raise ValueError("--max-scans must be positive")
        ids = ds.frame_ids[: args.max_scans]
    transform = None
    if args.sn_target:
        from rote.training.sn import sn_transform

        transform = sn_transform(args.sn_target, args.dataset, source_split=args.split)
        src, tgt = transform.sizes
        if distributed.current_world().is_main:
            print(f"SN: source Car size {np.round(src, 2).tolist()} -> target {np.round(tgt, 2).tolist()}")
    config = args.config if args.config is not None or args.init is not None else "small"
    path = train(
        config,
        args.dataset,
        args.out,
        split=args.split,
        init=args.init,
        use_ppscore=args.fbs,
        epochs=args.epochs,
        device=args.device,
        progress=not args.no_progress,
        frame_ids=ids,
        transform=transform,
        detector=args.detector,
        trust_checkpoint=args.trust_checkpoint,
        sync_bn=args.sync_bn,
    )
    if distributed.current_world().is_main:
        print(f"train: model written to {path}")
    distributed.finish()
    return 0
