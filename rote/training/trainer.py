"""Training a detector (PointRCNN or PV-RCNN, :mod:`rote.models.detectors`):
Adam with a one-cycle schedule, gradient clipping, a checkpoint per epoch,
resume after a crash, fixed seeds, a JSONL log.

Run folder layout (``out``)::

    config.yaml               the resolved config (a rerun must match it)
    checkpoints/epoch_NNN.pt  model, optimizer, schedule and epoch after each epoch
    log.jsonl                 one record per `log_every` iterations and per epoch
    model.pt                  the final model (what `rote predict` takes)
    gt_database.pkl           the ground-truth sampling database, when enabled
    losses.png                the loss curves

Under ``torchrun`` (:mod:`rote.training.distributed`) every process trains
on its share of each epoch's shuffled scans (:class:`GlobalBatchShare`,
seeded by ``train.seed`` and the epoch) with ``train.batch_size`` scans per
step, so the global batch is ``world_size x batch_size``; gradients are
averaged across the processes (DistributedDataParallel). Rank 0 alone
writes the files above; config.yaml then ends with a ``distributed``
section (world size, global batch, SyncBatchNorm) that a resume must match,
and every rank resumes from rank 0's last checkpoint.
"""

from __future__ import annotations

import json
import random
import time
from pathlib import Path

import numpy as np
import torch

from rote.models.detectors import get_detector, load_checkpoint, resolve_detector
from rote.training import distributed
from rote.training.data import DetectionDataset, GTDatabase, collate, pipeline_config, to_device
from rote.utils.atomic import atomic_open, atomic_write_text
from rote.utils.checks import as_positive_number
from rote.utils.lockfile import holds_folder_lock
from rote.utils.safe_pickle import load_checkpoint_file


def default_device() -> torch.device:
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def save_checkpoint(path, payload: dict) -> Path:
    path = Path(path)
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)
    return path


def _yaml_dump(cfg: dict) -> str:
    import yaml

    return yaml.safe_dump(cfg, sort_keys=False, default_flow_style=None)


def latest_checkpoint(out) -> Path | None:
    ckpts = sorted((Path(out) / "checkpoints").glob("epoch_*.pt"))
    return ckpts[-1] if ckpts else None


@holds_folder_lock("out")
def train(
    config,
    dataset,
    out,
    *,
    split="train",
    labels=None,
    init=None,
    use_ppscore=False,
    epochs=None,
    device=None,
    progress=True,
    frame_ids=None,
    transform=None,
    gt_labels_for_db=True,
    detector=None,
    lr=None,
    trust_checkpoint=False,
    sync_bn=False,
) -> Path:
    """Train (or fine-tune, with `init` a checkpoint) a detector; returns the
    path of ``out/model.pt``. Rerunning with the same arguments after a crash
    resumes from the last finished epoch; a finished run returns at once.

    * `config`: a name, YAML path or dict of the detector's configs
      (:func:`rote.models.load_config`, :func:`rote.models.load_pvrcnn_config`);
      ignored when `init` is given and `config` is None (the checkpoint's).
    * `detector`: ``"pointrcnn"`` or ``"pvrcnn"``; by default the `init`
      checkpoint's, else the one a config dict / YAML file is for, else
      PointRCNN (so ``"small"`` alone is PointRCNN's small config).
    * `dataset`: a KITTI-layout folder, `split` its ImageSets list.
    * `labels`: pseudo-labels ``{frame_id: (boxes, names)}`` instead of label_2.
    * `use_ppscore`: FB-S on the point head's targets (needs ``ppscore/``;
      PointRCNN only).
    * `epochs`: overrides ``train.epochs``; `lr`: overrides ``train.lr`` (the
      one-cycle maximum).
    * `trust_checkpoint`: load `init` and the run's epoch checkpoints even if
      ``torch.load(weights_only=True)`` refuses them (``weights_only=False``,
      which may run code they hold; :func:`rote.models.pointrcnn.read_checkpoint`).
    * `sync_bn`: under torchrun, BatchNorm statistics over the global batch
      (SyncBatchNorm; CUDA only, as torch's). No effect in one process.

    Under torchrun each process joins the run (:mod:`rote.training.distributed`):
    ``train.batch_size`` is per process, the learning rate is the config's
    (docs/scale.md has the scaling rule), rank 0 writes the run folder (which
    every node must see) and all ranks return once ``model.pt`` exists.

    A PV-RCNN config describes the network only: the data pipeline and the
    ``train.workers`` / ``train.log_every`` settings come from
    :data:`rote.training.data.VOXEL_PIPELINE`.
    """
    from tqdm import tqdm

    out = Path(out)
    init_ckpt = (
        load_checkpoint(init, trust=trust_checkpoint) if init is not None and not isinstance(init, dict) else init
    )
    if config is None:
        if init_ckpt is None:
            raise ValueError("train: give a config or a checkpoint to start from")
        config = init_ckpt["config"]
    det = resolve_detector(detector, config=config, ckpt=init_ckpt)
    if use_ppscore and not det.has_fbs:
        raise ValueError(
            f"FB-S (use_ppscore) needs PointRCNN's point classification stage; {det.label()} has "
            "none to apply it to (docs/method.md §5 adapts PV-RCNN with PO-F and FB-F only)"
        )
    cfg = det.load_config(config)
    if epochs is not None:
        if int(epochs) < 1:
            raise ValueError(f"epochs must be positive, got {epochs}")
        cfg["train"]["epochs"] = int(epochs)
    if lr is not None:
        cfg["train"]["lr"] = as_positive_number(lr, "lr")
    pipe = pipeline_config(cfg)  # cfg plus the data/train settings a PV-RCNN config leaves out
    t = pipe["train"]
    world, device = distributed.start(device)
    if sync_bn and world.distributed and device.type != "cuda":
        raise ValueError(
            f"--sync-bn: torch's SyncBatchNorm runs on CUDA devices only, not {device}; on CPUs "
            "leave it out (each process then normalises by its own batch)"
        )
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.yaml"
    text = _yaml_dump(cfg) + _distributed_section(world, t["batch_size"], sync_bn)
    _check_same_run(cfg_path, text)
    if world.is_main:
        atomic_write_text(cfg_path, text)
    distributed.barrier()
    if not cfg_path.is_file():
        raise ValueError(
            f"rank {world.rank} does not see {cfg_path}, which rank 0 wrote: the run folder must be "
            "on a filesystem that every node shares"
        )
    final = out / "model.pt"
    if final.is_file():
        return final

    seed = int(t["seed"])
    seed_everything(seed)
    gt_db = None
    if pipe["data"]["augment"]["gt_sampling"]["enabled"]:
        db_path = out / "gt_database.pkl"
        if world.is_main and not db_path.is_file():  # built by rank 0 alone, read by the others
            from rote.data import KittiDataset

            ds = KittiDataset(dataset, split)
            gt_db = GTDatabase.build(
                ds,
                cfg["model"]["classes"],
                labels=labels,
                with_ppscore=use_ppscore,
                frame_ids=frame_ids,
                transform=transform,
                progress=progress,
            )
            gt_db.save(db_path)
        distributed.barrier()
        if gt_db is None:
            gt_db = GTDatabase.load(db_path)
            if gt_db.with_ppscore != bool(use_ppscore):  # pragma: no cover - a hand-edited run folder
                raise ValueError(
                    f"{db_path} was built {'with' if gt_db.with_ppscore else 'without'} PP-scores; "
                    "delete it or use another --out"
                )
    data = DetectionDataset(
        dataset,
        cfg,
        split=split,
        train=True,
        labels=labels,
        use_ppscore=use_ppscore,
        gt_database=gt_db,
        seed=seed,
        transform=transform,
        frame_ids=frame_ids,
    )
    global_batch = t["batch_size"] * world.world_size
    if len(data) < global_batch:
        raise ValueError(
            f"{len(data)} training scans is fewer than one batch of {t['batch_size']}"
            + (f" on each of {world.world_size} processes" if world.distributed else "")
        )

    model = det.model_class(cfg).to(device)
    if init_ckpt is not None:
        model.load_state_dict(init_ckpt["model"])
    net = model
    if world.distributed:
        net = _data_parallel(model, device, sync_bn)
        model = net.module  # the SyncBatchNorm copy, when converted
    steps_per_epoch = len(data) // global_batch
    total = steps_per_epoch * t["epochs"]
    opt = torch.optim.AdamW(model.parameters(), lr=t["lr"], betas=(t["moms"][0], 0.99), weight_decay=t["weight_decay"])
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt,
        max_lr=t["lr"],
        total_steps=total,
        pct_start=t["pct_start"],
        div_factor=t["div_factor"],
        base_momentum=t["moms"][1],
        max_momentum=t["moms"][0],
        cycle_momentum=True,
    )
    start = 0
    last = distributed.broadcast(latest_checkpoint(out))  # every rank resumes from rank 0's last checkpoint
    if last is not None:
        state = load_checkpoint_file(last, device, trust=trust_checkpoint)  # tensors and plain data only
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start = state["epoch"]
    log_path = out / "log.jsonl"
    log = None
    if world.is_main:
        keep_log_of_finished_epochs(log_path, start)
        log = open(log_path, "a", encoding="utf-8")

    def write(record):
        if log is not None:
            log.write(json.dumps(record) + "\n")
            log.flush()

    loss_keys = det.loss_keys
    write(
        {
            "event": "start",
            "epoch": start,
            "detector": det.name,
            "device": str(device),
            "scans": len(data),
            "world_size": world.world_size,
            "global_batch": global_batch,
            "time": time.time(),
        }
    )
    progress = progress and world.is_main
    skipped = 0
    try:
        for epoch in range(start, t["epochs"]):
            seed_everything(seed + 1000 * epoch + 1_000_000 * world.rank)  # the model's draws: a stream per rank
            data.set_epoch(epoch)
            loader = _loader(data, t, epoch, seed, world)
            net.train()
            sums = {k: 0.0 for k in loss_keys}
            t0 = time.perf_counter()
            bar = tqdm(loader, desc=f"epoch {epoch + 1}/{t['epochs']}", disable=not progress, unit="batch")
            for it, batch in enumerate(bar):
                losses = net(to_device(batch, device))
                loss = losses["loss"]
                if not distributed.all_true(torch.isfinite(loss)):  # every rank skips the step, or none
                    skipped += 1
                    opt.zero_grad(set_to_none=True)
                    if skipped > max(3, total // 10):
                        raise RuntimeError(f"training diverged: {skipped} batches with a non-finite loss")
                    sched.step()
                    continue
                opt.zero_grad(set_to_none=True)
                loss.backward()
                grad = torch.nn.utils.clip_grad_norm_(model.parameters(), t["grad_clip"])
                opt.step()
                sched.step()
                vals = distributed.mean_over_ranks({k: float(losses[k].detach()) for k in loss_keys})
                for k in loss_keys:
                    sums[k] += vals[k]
                bar.set_postfix(loss=f"{vals['loss']:.3f}")
                if it % t["log_every"] == 0:
                    # The model's other outputs are foreground counts (point_fg, roi_fg, ...).
                    counts = distributed.mean_over_ranks({k: float(v) for k, v in losses.items() if k not in loss_keys})
                    write(
                        {
                            "event": "iter",
                            "epoch": epoch + 1,
                            "iter": it,
                            "step": epoch * steps_per_epoch + it,
                            "lr": sched.get_last_lr()[0],
                            "grad_norm": float(grad),
                            **counts,
                            **vals,
                        }
                    )
            n = max(1, steps_per_epoch)
            record = {
                "event": "epoch",
                "epoch": epoch + 1,
                "seconds": time.perf_counter() - t0,
                "scans_per_s": steps_per_epoch * global_batch / max(time.perf_counter() - t0, 1e-9),
                **{k: sums[k] / n for k in loss_keys},
            }
            # The record before the checkpoint: a run killed between the two
            # redoes the epoch, and the resume drops the record with the rest of it.
            write(record)
            if world.is_main:
                save_checkpoint(
                    out / "checkpoints" / f"epoch_{epoch + 1:03d}.pt",
                    {
                        "model": model.state_dict(),
                        "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict(),
                        "epoch": epoch + 1,
                        "config": cfg,
                        "format": det.checkpoint_format,
                    },
                )  # `rote predict` takes these too
    finally:
        if log is not None:
            log.close()
    if world.is_main:
        # The plot before model.pt: a finished run (model.pt there) is never entered again.
        try:
            plot_losses(log_path, out / "losses.png", loss_keys)
        except Exception as exc:  # a plot is a convenience, never a reason to lose a run
            print(f"(no loss plot: {exc})")
        save_checkpoint(final, model.checkpoint())
    distributed.barrier()  # the other ranks return once model.pt is there
    return final


def _distributed_section(world, batch_size: int, sync_bn: bool) -> str:
    """What config.yaml records of a data-parallel run (nothing for one process)."""
    if not world.distributed:
        return ""
    return _yaml_dump(
        {
            "distributed": {
                "world_size": world.world_size,
                "batch_per_process": int(batch_size),
                "global_batch": world.world_size * int(batch_size),
                "sync_bn": bool(sync_bn),
            }
        }
    )


def _split_distributed(text: str) -> tuple[str, dict | None]:
    """config.yaml's text without its ``distributed`` section, and the section."""
    import yaml

    head, sep, tail = text.partition("\ndistributed:")
    if not sep:
        return text, None
    return head + "\n", yaml.safe_load("distributed:" + tail)["distributed"]


def _check_same_run(cfg_path: Path, text: str) -> None:
    """Refuse a run folder that holds another config, or the same config
    trained by another number of processes (its schedule has other steps)."""
    if not cfg_path.is_file():
        return
    old = cfg_path.read_text(encoding="utf-8")
    if old == text:
        return
    (old_cfg, old_section), (cfg, section) = _split_distributed(old), _split_distributed(text)
    if old_cfg == cfg:

        def said(d):
            return (
                "1 process"
                if not d
                else (
                    f"{d['world_size']} processes (global batch {d['global_batch']}"
                    f"{', SyncBatchNorm' if d.get('sync_bn') else ''})"
                )
            )

        raise ValueError(
            f"{cfg_path.parent} holds a run trained by {said(old_section)}, not {said(section)}: "
            "resume it as it was launched, or use another --out"
        )
    raise ValueError(f"{cfg_path.parent} holds a run with a different config ({cfg_path}); use another --out")


class GlobalBatchShare(torch.utils.data.DistributedSampler):
    """A rank's share of the epoch's batches: the batches one process would
    draw with a batch of ``world_size x batch_size`` (the same shuffle, seeded
    by ``seed + epoch``), each cut into world_size contiguous pieces, piece r
    to rank r. So step k of all ranks together is step k of that process,
    scan for scan and in order. (torch's own DistributedSampler shuffles
    with the same seed but not the same draws as a shuffling DataLoader.)"""

    def __init__(self, data, batch_size: int, world, seed: int):
        super().__init__(data, num_replicas=world.world_size, rank=world.rank, shuffle=True, seed=seed, drop_last=True)
        self.batch_size = int(batch_size)

    def _global_batches(self):
        gen = torch.Generator().manual_seed(self.seed + self.epoch)
        return torch.utils.data.DataLoader(
            range(len(self.dataset)),
            batch_size=self.batch_size * self.num_replicas,
            shuffle=True,
            drop_last=True,
            generator=gen,
        )

    def __iter__(self):
        lo = self.rank * self.batch_size
        for batch in self._global_batches():
            yield from batch[lo : lo + self.batch_size].tolist()

    def __len__(self) -> int:
        return len(self.dataset) // (self.batch_size * self.num_replicas) * self.batch_size


def _loader(data, t, epoch: int, seed: int, world):
    """The epoch's batches, shuffled by a generator seeded by ``seed + epoch``;
    in a data-parallel run, this rank's share of them (:class:`GlobalBatchShare`)."""
    if not world.distributed:
        gen = torch.Generator().manual_seed(seed + epoch)
        return torch.utils.data.DataLoader(
            data,
            batch_size=t["batch_size"],
            shuffle=True,
            drop_last=True,
            collate_fn=collate,
            num_workers=t["workers"],
            generator=gen,
        )
    sampler = GlobalBatchShare(data, t["batch_size"], world, seed)
    sampler.set_epoch(epoch)
    return torch.utils.data.DataLoader(
        data, batch_size=t["batch_size"], sampler=sampler, drop_last=True, collate_fn=collate, num_workers=t["workers"]
    )


def _data_parallel(model, device, sync_bn: bool):
    """`model` wrapped for DistributedDataParallel (its BatchNorm layers made
    SyncBatchNorm first when asked). Unused parameters are looked for: a
    batch without foreground RoIs leaves the box layers out of the graph."""
    if sync_bn:
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    ids = None
    if device.type == "cuda":
        ids = [device.index if device.index is not None else torch.cuda.current_device()]
    return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids, find_unused_parameters=True)


def keep_log_of_finished_epochs(log_path: Path, epochs: int) -> None:
    """Rewrite a run's log with the records of its first `epochs` epochs
    (those its checkpoint holds) and its start records: a killed run's
    records of the epoch it did not finish, and a line the kill cut short,
    would otherwise stay next to the records of that epoch done again."""
    if not log_path.is_file():
        return
    kept = []
    for line in log_path.read_text(encoding="utf-8").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # cut short by a kill
        if isinstance(rec, dict) and rec.get("event") in ("iter", "epoch") and rec.get("epoch", 0) > epochs:
            continue
        kept.append(line + "\n")
    atomic_write_text(log_path, "".join(kept))


def read_log(path) -> list[dict]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_losses(log_path, png, loss_keys=None) -> Path:
    """The loss curves of a run's log; `loss_keys` default to those of the
    detector its last start record names (PointRCNN for older logs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = read_log(log_path)
    if loss_keys is None:
        starts = [r for r in log if r.get("event") == "start"]
        loss_keys = get_detector(starts[-1].get("detector", "pointrcnn") if starts else "pointrcnn").loss_keys
    recs = [r for r in log if r.get("event") == "iter"]
    if not recs:
        raise ValueError("no iterations logged")
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = [r["step"] for r in recs]
    for k in loss_keys:
        ax.plot(steps, [r[k] for r in recs], label=k, lw=1.5 if k == "loss" else 1)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_open(png, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    plt.close(fig)
    return Path(png)


__all__ = [
    "default_device",
    "latest_checkpoint",
    "plot_losses",
    "read_log",
    "save_checkpoint",
    "seed_everything",
    "train",
]
