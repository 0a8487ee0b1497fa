"""Training and inference throughput of PointRCNN or PV-RCNN (scans per second).

    python benchmarks/bench_train.py [--detector pointrcnn|pvrcnn] [--config small] [--dataset DIR] [--iters 10]

Times full training steps (data pipeline with augmentation and ground-truth
sampling, forward, backward, Adam step) and inference (forward and
post-processing) of the config on real scans: the given dataset, or a
simulated kitti-like one (200 m, 2 drives) written to a temporary folder.
CUDA when available. Prints the device and thread count with the figures; on
a shared machine, run it when the machine is otherwise idle.
"""

from __future__ import annotations

import argparse
import dataclasses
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
    args = ap.parse_args()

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
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    model.train()

    def step(i):
        batch = collate([data[(i * bs + k) % len(data)] for k in range(bs)])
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
    for i in range(args.iters):
        step(i + 2)
    if device.type == "cuda":
        torch.cuda.synchronize()
    train_s = (time.perf_counter() - t0) / (args.iters * bs)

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
        same = all(a["boxes"].shape == b["boxes"].shape and torch.allclose(a["boxes"], b["boxes"], atol=1e-5) and torch.allclose(a["scores"], b["scores"],
                                                                                       atol=1e-6)
                   for pa, pb in zip(preds, preds_one) for a, b in zip(pa, pb))
        one_pass = (chunk, one_pass_s, same)
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    points = pipe["data"]["num_points"]
    points = "every in-range point" if points is None else f"{points} points"
    print(f"{det.label()} '{args.config}' ({points}, batch {bs}) on {where}:")
    print(f"  training:  {1 / train_s:6.2f} scans/s  ({train_s:.3f} s/scan, data pipeline included)")
    print(f"  inference: {1 / infer_s:6.2f} scans/s  ({infer_s:.3f} s/scan, model only)")
    if one_pass is not None:
        chunk, one_pass_s, same = one_pass
        print(f"  inference with the RoI head in one pass instead of chunks of {chunk}: {1 / one_pass_s:6.2f} scans/s"
              f" -> chunks {one_pass_s / infer_s:.2f}x faster, {'the same' if same else 'DIFFERENT'} detections")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
