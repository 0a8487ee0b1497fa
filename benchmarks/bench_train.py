"""Training and inference throughput of PointRCNN or PV-RCNN (scans per second).

    python benchmarks/bench_train.py [--detector pointrcnn|pvrcnn] [--config small] [--dataset DIR] [--iters 10]
                                     [--nproc N]

Times full training steps (data pipeline with augmentation and ground-truth
sampling, forward, backward, Adam step) and inference (forward and
post-processing) of the config on real scans: the given dataset, or a
simulated kitti-like one (200 m, 2 drives) written to a temporary folder.
CUDA when available. Prints the device and thread count with the figures; on
a shared machine, run it when the machine is otherwise idle.

``--nproc N`` also times the same training steps data-parallel: N processes
(gloo on CPUs, each with its share of the cores; NCCL on N GPUs), each with
the config's batch, their gradients averaged by DistributedDataParallel, and
prints their scans per second against one process's, and whether the
processes' weights still agree after the steps (they must: a correctness
check of the gradient exchange).
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import time
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--detector", default="pointrcnn", choices=("pointrcnn", "pvrcnn"))
    ap.add_argument("--config", default="small")
    ap.add_argument("--dataset", default=None, help="KITTI-layout dataset (default: simulate a kitti-like one)")
    ap.add_argument("--iters", type=int, default=10, help="timed training steps (after 2 warm-up steps)")
    ap.add_argument("--device", default=None)
    ap.add_argument(
        "--nproc",
        type=int,
        default=1,
        help="also time N data-parallel processes against one (default 1: one process only)",
    )
    args = ap.parse_args()
    if args.nproc < 1:
        ap.error("--nproc must be positive")

    from rote.data import KittiDataset
    from rote.models.detectors import get_detector
    from rote.training import DetectionDataset, GTDatabase, collate
    from rote.training.data import pipeline_config, to_device
    from rote.training.trainer import default_device

    tmp = None
    if args.dataset is None:
        from rote.sim import get_preset, simulate

        tmp = tempfile.TemporaryDirectory()
        p = get_preset("kitti-like")
        p = get_preset(p, route_length=200.0, traversals=2)
        root = Path(tmp.name) / "kitti"
        print("simulating a kitti-like dataset ...")
        simulate(root, p, seed=0, progress=False)
    else:
        root = Path(args.dataset)
    device = torch.device(args.device) if args.device else default_device()
    ds = KittiDataset(root, "train")
    det = get_detector(args.detector)
    model = det.model_class(args.config).to(device)
    cfg = model.config
    pipe = pipeline_config(cfg)  # PV-RCNN configs leave the data pipeline out
    bs = pipe["train"]["batch_size"]
    db = GTDatabase.build(ds, cfg["model"]["classes"], progress=False)
    data = DetectionDataset(ds, cfg, train=True, gt_database=db)
    train_s = timed_steps(model, data, bs, device, args.iters) / (args.iters * bs)
    parallel = None
    if args.nproc > 1:
        with tempfile.TemporaryDirectory() as db_dir:  # the processes read the same database
            db_path = Path(db_dir) / "gt_database.pkl"
            db.save(db_path)
            parallel = data_parallel_throughput(args, root, db_path, device)
        if device.type == "cpu":  # one process on a process's share of the cores: the exchange's own cost
            threads = torch.get_num_threads()
            torch.set_num_threads(parallel["threads"])
            try:
                parallel["one_s"] = timed_steps(model, data, bs, device, args.iters) / (args.iters * bs)
            finally:
                torch.set_num_threads(threads)

    model.eval()
    infer = DetectionDataset(ds, cfg, train=False)
    n_inf = min(len(infer), args.iters * bs)
    batches = [collate([infer[(i + k) % len(infer)] for k in range(bs)]) for i in range(0, n_inf, bs)]

    def inference():
        with torch.no_grad():
            model(to_device(batches[0], device))
            t0 = time.perf_counter()
            out = [model(to_device(b, device)) for b in batches]
            if device.type == "cuda":
                torch.cuda.synchronize()
        return (time.perf_counter() - t0) / (len(batches) * bs), out

    infer_s, preds = inference()
    one_pass = None
    if args.detector == "pointrcnn" and device.type == "cpu":
        # The alternative: every RoI of a batch through the RoI head at once.
        from rote.models import roi_head

        chunk, roi_head.EVAL_CHUNK_ON_CPU = roi_head.EVAL_CHUNK_ON_CPU, 1 << 30
        try:
            one_pass_s, preds_one = inference()
        finally:
            roi_head.EVAL_CHUNK_ON_CPU = chunk
        same = all(
            a["boxes"].shape == b["boxes"].shape
            and torch.allclose(a["boxes"], b["boxes"], atol=1e-5)
            and torch.allclose(a["scores"], b["scores"], atol=1e-6)
            for pa, pb in zip(preds, preds_one)
            for a, b in zip(pa, pb)
        )
        one_pass = (chunk, one_pass_s, same)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    points = pipe["data"]["num_points"]
    points = "every in-range point" if points is None else f"{points} points"
    print(f"{det.label()} '{args.config}' ({points}, batch {bs}) on {where}:")
    print(f"  training:  {1 / train_s:6.2f} scans/s  ({train_s:.3f} s/scan, data pipeline included)")
    print(f"  inference: {1 / infer_s:6.2f} scans/s  ({infer_s:.3f} s/scan, model only)")
    if one_pass is not None:
        chunk, one_pass_s, same = one_pass
        print(
            f"  inference with the RoI head in one pass instead of chunks of {chunk}: {1 / one_pass_s:6.2f} scans/s"
            f" -> chunks {one_pass_s / infer_s:.2f}x faster, {'the same' if same else 'DIFFERENT'} detections"
        )
    if parallel is not None:
        n = args.nproc
        what = f"NCCL, {n} GPUs" if device.type == "cuda" else f"gloo, {parallel['threads']} thread(s) each"
        print(f"  training, {n} data-parallel processes x batch {bs} (global batch {n * bs}; {what}):")
        print(
            f"             {parallel['scans_per_s']:6.2f} scans/s  ({parallel['scans_per_s'] / n:.2f} per process; "
            f"{parallel['scans_per_s'] * train_s:.2f}x one process's {1 / train_s:.2f})"
        )
        if "one_s" in parallel:
            per = 1 / parallel["one_s"]
            print(
                f"             one process on {parallel['threads']} thread(s): {per:.2f} scans/s -> the {n} processes "
                f"do {parallel['scans_per_s'] / (n * per):.0%} of {n}x that"
            )
        print(f"  the processes' weights after the steps: {'the same' if parallel['agree'] else 'DIFFERENT'}")
    if tmp is not None:
        tmp.cleanup()


def timed_steps(model, data, bs, device, iters, rank=0, world_size=1) -> float:
    """Seconds of `iters` training steps (after 2 warm-up steps): step i of
    rank r takes the scans of batch i * world_size + r."""
    from rote.training import collate
    from rote.training.data import to_device

    params = model.parameters()
    opt = torch.optim.AdamW(params, lr=1e-3)
    model.train()

    def step(i):
        first = (i * world_size + rank) * bs
        batch = collate([data[(first + k) % len(data)] for k in range(bs)])
        losses = model(to_device(batch, device))
        opt.zero_grad()
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()

    for i in range(2):
        step(i)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for i in range(iters):
        step(i + 2)
    if device.type == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - t0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def data_parallel_throughput(args, root, db_path, device) -> dict:
    """Scans per second of `args.nproc` DistributedDataParallel processes on
    loopback, and whether their weights agree after the steps."""
    import torch.multiprocessing as mp

    if device.type == "cuda" and torch.cuda.device_count() < args.nproc:
        raise SystemExit(f"--nproc {args.nproc}: this machine has {torch.cuda.device_count()} GPU(s)")
    threads = max(1, (os.cpu_count() or 1) // args.nproc)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(_free_port()))
    with tempfile.TemporaryDirectory() as tmp:
        result = Path(tmp) / "result.txt"
        mp.start_processes(
            _parallel_worker,
            args=(args, str(root), str(db_path), device.type, threads, str(result)),
            nprocs=args.nproc,
            start_method="spawn",
        )
        seconds, agree = result.read_text().split()
    bs = _batch_size(args)
    return {"scans_per_s": args.nproc * args.iters * bs / float(seconds), "agree": agree == "1", "threads": threads}


def _batch_size(args) -> int:
    from rote.models.detectors import get_detector
    from rote.training.data import pipeline_config

    return pipeline_config(get_detector(args.detector).load_config(args.config))["train"]["batch_size"]


def _parallel_worker(rank, args, root, db_path, device_type, threads, result):
    import torch.distributed as dist

    from rote.data import KittiDataset
    from rote.models.detectors import get_detector
    from rote.training import DetectionDataset, GTDatabase

    torch.set_num_threads(threads)
    device = torch.device("cuda", rank) if device_type == "cuda" else torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=args.nproc)
    try:
        torch.manual_seed(0)
        model = get_detector(args.detector).model_class(args.config).to(device)
        data = DetectionDataset(
            KittiDataset(root, "train"), model.config, train=True, gt_database=GTDatabase.load(db_path)
        )
        ddp = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[rank] if device.type == "cuda" else None, find_unused_parameters=True
        )
        seconds = timed_steps(ddp, data, _batch_size(args), device, args.iters, rank, args.nproc)
        slowest = torch.tensor([seconds], dtype=torch.float64, device=device)
        dist.all_reduce(slowest, op=dist.ReduceOp.MAX)
        flat = torch.cat([p.detach().reshape(-1).double() for p in model.parameters()])
        lo, hi = flat.clone(), flat.clone()
        dist.all_reduce(lo, op=dist.ReduceOp.MIN)
        dist.all_reduce(hi, op=dist.ReduceOp.MAX)
        if rank == 0:
            Path(result).write_text(f"{float(slowest)} {int(torch.equal(lo, hi))}\n")
    finally:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
