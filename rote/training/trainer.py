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

import dataclasses
import json
import random
import time
from pathlib import Path

import numpy as np
import torch

from rote.models.detectors import Detector, get_detector, load_checkpoint, resolve_detector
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
    out = Path(out)
    init_ckpt = (
        load_checkpoint(init, trust=trust_checkpoint) if init is not None and not isinstance(init, dict) else init
    )
    det, cfg, pipe = _resolve_config(config, init_ckpt, detector, use_ppscore, epochs, lr)
    run = _join_run(out, det, cfg, pipe, device, sync_bn)
    if run.final.is_file():
        return run.final

    seed_everything(run.seed)
    # Which scans train, with which labels: the ground-truth database is drawn from the same.
    samples = dict(labels=labels, use_ppscore=use_ppscore, frame_ids=frame_ids, transform=transform)
    gt_db = None
    if pipe["data"]["augment"]["gt_sampling"]["enabled"]:
        gt_db = _gt_database(run, dataset, split, progress=progress, **samples)
    data = _training_data(run, dataset, split, gt_db, **samples)
    optim = _optimisation(run, len(data), init_ckpt, sync_bn)
    start = _resume(run, optim, trust_checkpoint)
    log_path = _train_epochs(run, optim, data, start, progress=progress and run.world.is_main)
    if run.world.is_main:
        _save_final_model(run, optim.model, log_path)
    distributed.barrier()  # the other ranks return once model.pt is there
    return run.final


@dataclasses.dataclass
class TrainRun:
    """What :func:`train`'s steps share: the run folder, the detector and its
    resolved config, and this process's place in the run."""

    out: Path
    det: Detector
    cfg: dict  # the detector's config, as config.yaml and the checkpoints record it
    t: dict  # its train settings (for PV-RCNN, with the pipeline's workers and log_every)
    world: distributed.World
    device: torch.device

    @property
    def final(self) -> Path:
        return self.out / "model.pt"

    @property
    def seed(self) -> int:
        return int(self.t["seed"])

    @property
    def global_batch(self) -> int:
        """Scans per optimisation step over all the processes."""
        return self.t["batch_size"] * self.world.world_size


@dataclasses.dataclass
class Optimisation:
    """The model being trained and what steps it: AdamW, the one-cycle
    schedule over the run's steps and the count of skipped (non-finite) batches."""

    model: torch.nn.Module  # what the checkpoints hold
    net: torch.nn.Module  # what runs the batches: `model`, or its DistributedDataParallel wrapper
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.OneCycleLR
    steps_per_epoch: int
    total: int  # steps in the whole run
    skipped: int = 0


class RunLog:
    """The run's log.jsonl, open for appending on rank 0 (after dropping the
    records of epochs past `finished_epochs`); the other ranks write nothing."""

    def __init__(self, path: Path, world, finished_epochs: int):
        self.path = path
        self.file = None
        if world.is_main:
            keep_log_of_finished_epochs(path, finished_epochs)
            self.file = open(path, "a", encoding="utf-8")

    def write(self, record: dict) -> None:
        if self.file is not None:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


def _resolve_config(config, init_ckpt, detector, use_ppscore, epochs, lr):
    """The detector, its config (with `epochs` and `lr` applied) and the
    pipeline config (the data/train settings a PV-RCNN config leaves out)."""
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
    return det, cfg, pipeline_config(cfg)


def _join_run(out: Path, det, cfg: dict, pipe: dict, device, sync_bn: bool) -> TrainRun:
    """Join the run's processes and record its config in ``out/config.yaml``
    (rank 0 writes it; a folder that holds another run is refused)."""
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
    return TrainRun(out=out, det=det, cfg=cfg, t=t, world=world, device=device)


def _gt_database(run: TrainRun, dataset, split, *, labels, use_ppscore, frame_ids, transform, progress) -> GTDatabase:
    """The run's ground-truth sampling database, ``gt_database.pkl``: built
    by rank 0 alone when it is not there yet, read by the others."""
    db_path = run.out / "gt_database.pkl"
    gt_db = None
    if run.world.is_main and not db_path.is_file():
        from rote.data import KittiDataset

        ds = KittiDataset(dataset, split)
        gt_db = GTDatabase.build(
            ds,
            run.cfg["model"]["classes"],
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
    return gt_db


def _training_data(run: TrainRun, dataset, split, gt_db, *, labels, use_ppscore, frame_ids, transform):
    """The training samples; refused when they do not fill one global batch."""
    data = DetectionDataset(
        dataset,
        run.cfg,
        split=split,
        train=True,
        labels=labels,
        use_ppscore=use_ppscore,
        gt_database=gt_db,
        seed=run.seed,
        transform=transform,
        frame_ids=frame_ids,
    )
    if len(data) < run.global_batch:
        raise ValueError(
            f"{len(data)} training scans is fewer than one batch of {run.t['batch_size']}"
            + (f" on each of {run.world.world_size} processes" if run.world.distributed else "")
        )
    return data


def _optimisation(run: TrainRun, scans: int, init_ckpt, sync_bn: bool) -> Optimisation:
    """The model (`init_ckpt`'s weights, when given; wrapped for data
    parallelism under torchrun), AdamW and the one-cycle schedule."""
    t = run.t
    model = run.det.model_class(run.cfg).to(run.device)
    if init_ckpt is not None:
        model.load_state_dict(init_ckpt["model"])
    net = model
    if run.world.distributed:
        net = _data_parallel(model, run.device, sync_bn)
        model = net.module  # the SyncBatchNorm copy, when converted
    steps_per_epoch = scans // run.global_batch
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
    return Optimisation(model=model, net=net, opt=opt, sched=sched, steps_per_epoch=steps_per_epoch, total=total)


def _resume(run: TrainRun, optim: Optimisation, trust_checkpoint: bool) -> int:
    """Load the run's last epoch checkpoint, if any, into `optim`; returns
    the epochs it has finished. Every rank resumes from rank 0's last checkpoint."""
    last = distributed.broadcast(latest_checkpoint(run.out))
    if last is None:
        return 0
    state = load_checkpoint_file(last, run.device, trust=trust_checkpoint)  # tensors and plain data only
    optim.model.load_state_dict(state["model"])
    optim.opt.load_state_dict(state["optimizer"])
    optim.sched.load_state_dict(state["scheduler"])
    return state["epoch"]


def _start_record(run: TrainRun, start: int, scans: int) -> dict:
    return {
        "event": "start",
        "epoch": start,
        "detector": run.det.name,
        "device": str(run.device),
        "scans": scans,
        "world_size": run.world.world_size,
        "global_batch": run.global_batch,
        "time": time.time(),
    }


def _train_epochs(run: TrainRun, optim: Optimisation, data, start: int, progress: bool) -> Path:
    """The epochs after the `start` finished ones, each logged and then
    checkpointed, in log.jsonl after a start record; returns the log's path."""
    log = RunLog(run.out / "log.jsonl", run.world, start)
    log.write(_start_record(run, start, len(data)))
    try:
        for epoch in range(start, run.t["epochs"]):
            record = _train_epoch(run, optim, data, epoch, log, progress)
            # The record before the checkpoint: a run killed between the two
            # redoes the epoch, and the resume drops the record with the rest of it.
            log.write(record)
            if run.world.is_main:
                _save_epoch(run, optim, epoch)
    finally:
        log.close()
    return log.path


def _train_epoch(run: TrainRun, optim: Optimisation, data, epoch: int, log: RunLog, progress: bool) -> dict:
    """Train epoch `epoch` (from 0), logging every ``log_every``-th step;
    returns the epoch's record (its time and mean losses)."""
    from tqdm import tqdm

    t, loss_keys = run.t, run.det.loss_keys
    seed_everything(run.seed + 1000 * epoch + 1_000_000 * run.world.rank)  # the model's draws: a stream per rank
    data.set_epoch(epoch)
    loader = _loader(data, t, epoch, run.seed, run.world)
    optim.net.train()
    sums = {k: 0.0 for k in loss_keys}
    t0 = time.perf_counter()
    bar = tqdm(loader, desc=f"epoch {epoch + 1}/{t['epochs']}", disable=not progress, unit="batch")
    for it, batch in enumerate(bar):
        done = _step(run, optim, batch)
        if done is None:
            continue
        losses, vals, grad = done
        for k in loss_keys:
            sums[k] += vals[k]
        bar.set_postfix(loss=f"{vals['loss']:.3f}")
        if it % t["log_every"] == 0:
            # The model's other outputs are foreground counts (point_fg, roi_fg, ...).
            counts = distributed.mean_over_ranks({k: float(v) for k, v in losses.items() if k not in loss_keys})
            log.write(
                {
                    "event": "iter",
                    "epoch": epoch + 1,
                    "iter": it,
                    "step": epoch * optim.steps_per_epoch + it,
                    "lr": optim.sched.get_last_lr()[0],
                    "grad_norm": float(grad),
                    **counts,
                    **vals,
                }
            )
    n = max(1, optim.steps_per_epoch)
    return {
        "event": "epoch",
        "epoch": epoch + 1,
        "seconds": time.perf_counter() - t0,
        "scans_per_s": optim.steps_per_epoch * run.global_batch / max(time.perf_counter() - t0, 1e-9),
        **{k: sums[k] / n for k in loss_keys},
    }


def _step(run: TrainRun, optim: Optimisation, batch):
    """One optimisation step on `batch`: its losses, their means over the
    ranks and the gradient norm before clipping. None for a batch whose loss
    is not finite on some rank: every rank then skips it (the schedule still
    advances), and too many of them end the run."""
    losses = optim.net(to_device(batch, run.device))
    loss = losses["loss"]
    if not distributed.all_true(torch.isfinite(loss)):  # every rank skips the step, or none
        optim.skipped += 1
        optim.opt.zero_grad(set_to_none=True)
        if optim.skipped > max(3, optim.total // 10):
            raise RuntimeError(f"training diverged: {optim.skipped} batches with a non-finite loss")
        optim.sched.step()
        return None
    optim.opt.zero_grad(set_to_none=True)
    loss.backward()
    grad = torch.nn.utils.clip_grad_norm_(optim.model.parameters(), run.t["grad_clip"])
    optim.opt.step()
    optim.sched.step()
    vals = distributed.mean_over_ranks({k: float(losses[k].detach()) for k in run.det.loss_keys})
    return losses, vals, grad


def _save_epoch(run: TrainRun, optim: Optimisation, epoch: int) -> Path:
    """``checkpoints/epoch_NNN.pt`` after epoch `epoch` (from 0): what a
    resume needs (`rote predict` takes these too)."""
    return save_checkpoint(
        run.out / "checkpoints" / f"epoch_{epoch + 1:03d}.pt",
        {
            "model": optim.model.state_dict(),
            "optimizer": optim.opt.state_dict(),
            "scheduler": optim.sched.state_dict(),
            "epoch": epoch + 1,
            "config": run.cfg,
            "format": run.det.checkpoint_format,
        },
    )


def _save_final_model(run: TrainRun, model, log_path: Path) -> None:
    """``losses.png``, then ``model.pt``: the plot first, since a finished
    run (model.pt there) is never entered again."""
    try:
        plot_losses(log_path, run.out / "losses.png", run.det.loss_keys)
    except Exception as exc:  # a plot is a convenience, never a reason to lose a run
        print(f"(no loss plot: {exc})")
    save_checkpoint(run.final, model.checkpoint())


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
