"""`rote predict`: run a trained detector over a split and write OpenPCDet's result.pkl."""

from __future__ import annotations


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "predict",
        help="detect objects with a trained PointRCNN or PV-RCNN; writes an OpenPCDet result.pkl",
        description="Run a checkpoint of `rote train` (PointRCNN or PV-RCNN: the checkpoint says which) over "
        "the scans of a split and write the detections in OpenPCDet's result.pkl layout (frame_id, "
        "name, score, boxes_lidar and the KITTI camera fields), which `rote eval` and `rote refine` "
        "read. Under torchrun (torchrun --nproc_per_node N -m rote predict ...) the scans are "
        "split across the processes and rank 0 writes the file.",
    )
    p.add_argument("--ckpt", required=True, help="checkpoint (model.pt of a `rote train` run)")
    p.add_argument(
        "--trust-checkpoint",
        action="store_true",
        help="load the checkpoint even if it holds more than tensors and plain data (torch.load with "
        "weights_only=False, which may run code the file holds: only for files you trust)",
    )
    p.add_argument("--dataset", required=True, help="KITTI-layout dataset folder")
    p.add_argument("--split", default="val", help="ImageSets split (default val)")
    p.add_argument("--out", required=True, help="output file (.pkl, or .npz)")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument(
        "--device",
        default=None,
        help="torch device (default cuda if available, else cpu; under torchrun each process's own GPU)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from rote.models import load_model
    from rote.training import distributed, predict_to_file

    if args.batch_size < 1:
        raise ValueError("--batch-size must be positive")
    world, device = distributed.start(args.device)
    model = load_model(args.ckpt, map_location=device, trust=args.trust_checkpoint)
    stats = {}
    dets = predict_to_file(
        model,
        args.dataset,
        args.out,
        split=args.split,
        batch_size=args.batch_size,
        device=device,
        progress=not args.no_progress,
        stats=stats,
    )
    if world.is_main:
        n = sum(len(d["name"]) for d in dets)
        ranks = f", {world.world_size} processes" if world.distributed else ""
        print(f"predict: {n} detections on {len(dets)} scans ({stats['scans_per_s']:.1f} scans/s{ranks}) -> {args.out}")
    distributed.finish()
    return 0
