"""Data-parallel processes for training and prediction (torch.distributed).

A command launched by ``torchrun`` (``torchrun --nproc_per_node N -m rote
train ...``) finds ``RANK``, ``WORLD_SIZE`` and ``LOCAL_RANK`` in its
environment; :func:`start` joins the process group they describe once per
process: NCCL when the process trains on a GPU (each process on
``cuda:LOCAL_RANK``), gloo on CPUs. Barriers and the small messages between
ranks go through a gloo group in both cases, so that rank 0 may work alone
(refining pseudo-labels, say) while the others wait without a GPU watchdog
firing.

Without torchrun, or with a world of one process, every helper here is a
no-op that returns its input: the single-process code paths stay as they were.

``ROTE_DIST_TIMEOUT_MIN`` (minutes, default 180) bounds how long a rank waits
for the others at a barrier: a crashed rank is noticed by torchrun, which
stops the rest, so the bound only matters for a rank that hangs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch

ENV_NAMES = ("RANK", "WORLD_SIZE", "LOCAL_RANK")
DEFAULT_TIMEOUT_MIN = 180.0

_state = {"cpu_group": None}  # the gloo group for barriers and objects, once the process group exists


@dataclass(frozen=True)
class World:
    """This process's place among the data-parallel processes."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the one writer of checkpoints, logs, progress and result files."""
        return self.rank == 0


SINGLE = World()


def world_from_env(env=None) -> World:
    """The torchrun launch this process belongs to, from ``RANK``,
    ``WORLD_SIZE`` and ``LOCAL_RANK``; a single process when ``WORLD_SIZE``
    is unset. A partial or inconsistent set is a ValueError naming the variable."""
    env = os.environ if env is None else env
    if "WORLD_SIZE" not in env:
        return SINGLE
    values = {}
    for name in ENV_NAMES:
        raw = env.get(name)
        if raw is None:
            raise ValueError(
                f"WORLD_SIZE is set but {name} is not: launch data-parallel runs with torchrun, "
                "which sets RANK, WORLD_SIZE and LOCAL_RANK"
            )
        try:
            values[name] = int(raw)
        except ValueError:
            raise ValueError(f"{name}={raw!r} is not an integer") from None
    world = World(rank=values["RANK"], world_size=values["WORLD_SIZE"], local_rank=values["LOCAL_RANK"])
    if world.world_size < 1:
        raise ValueError(f"WORLD_SIZE={world.world_size} must be at least 1")
    if not 0 <= world.rank < world.world_size:
        raise ValueError(f"RANK={world.rank} is outside 0..{world.world_size - 1} (WORLD_SIZE={world.world_size})")
    if world.local_rank < 0:
        raise ValueError(f"LOCAL_RANK={world.local_rank} must not be negative")
    return world


def current_world() -> World:
    """:func:`world_from_env` (cheap; needs no process group)."""
    return world_from_env()


def process_device(device, world: World) -> torch.device:
    """The device this process computes on: `device`, by default CUDA when
    available, else the CPU. In a data-parallel run a bare ``cuda`` means
    this process's GPU, ``cuda:LOCAL_RANK``."""
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(device)
    if world.distributed and device.type == "cuda":
        if device.index is None:
            device = torch.device("cuda", world.local_rank)
        if device.index >= torch.cuda.device_count():
            raise ValueError(
                f"rank {world.rank} wants {device} but this node has {torch.cuda.device_count()} "
                "GPU(s): give torchrun at most one process per GPU (--nproc_per_node)"
            )
    return device


def _timeout() -> timedelta:
    raw = os.environ.get("ROTE_DIST_TIMEOUT_MIN", str(DEFAULT_TIMEOUT_MIN))
    try:
        minutes = float(raw)
    except ValueError:
        raise ValueError(f"ROTE_DIST_TIMEOUT_MIN={raw!r} is not a number of minutes") from None
    if not minutes > 0:
        raise ValueError(f"ROTE_DIST_TIMEOUT_MIN={raw!r} must be positive")
    return timedelta(minutes=minutes)


def start(device=None) -> tuple[World, torch.device]:
    """This process's :class:`World` and device (:func:`process_device`),
    joining the process group on the first call of a data-parallel run:
    NCCL for a CUDA device, gloo otherwise (``MASTER_ADDR`` and
    ``MASTER_PORT`` come from torchrun)."""
    import torch.distributed as dist

    world = current_world()
    device = process_device(device, world)
    if not world.distributed:
        return world, device
    if device.type == "cuda":
        torch.cuda.set_device(device)  # a bare "cuda" elsewhere then means this rank's GPU
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        dist.init_process_group(backend, timeout=_timeout())
        group = dist.new_group(backend="gloo", timeout=_timeout()) if backend != "gloo" else dist.group.WORLD
        _state["cpu_group"] = group
    elif dist.get_backend() == "nccl" and device.type != "cuda":
        raise ValueError(
            f"this run's process group uses NCCL, which cannot reduce tensors on {device}: "
            "give every step of the run the same device"
        )
    if dist.get_world_size() != world.world_size:  # pragma: no cover - a group made by someone else
        raise ValueError(f"the process group has {dist.get_world_size()} processes, WORLD_SIZE says {world.world_size}")
    return world, device


def _active() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def _cpu_group():
    import torch.distributed as dist

    return _state["cpu_group"] if _state["cpu_group"] is not None else dist.group.WORLD


def barrier() -> None:
    """Wait for every rank (no-op in one process)."""
    if _active():
        import torch.distributed as dist

        dist.barrier(group=_cpu_group())


def broadcast(obj):
    """Rank 0's `obj` on every rank (a picklable object; in one process, `obj`)."""
    if not _active():
        return obj
    import torch.distributed as dist

    box = [obj]
    dist.broadcast_object_list(box, src=0, group=_cpu_group())
    return box[0]


def _reduce(values: list[float], op) -> list[float]:
    import torch.distributed as dist

    t = torch.tensor(values, dtype=torch.float64)
    dist.all_reduce(t, op=op, group=_cpu_group())
    return t.tolist()


def all_true(flag) -> bool:
    """True when `flag` (a bool or one-element tensor) is true on every rank:
    the ranks must take the same branch around a collective step."""
    if not _active():
        return bool(flag)
    import torch.distributed as dist

    return _reduce([1.0 if bool(flag) else 0.0], dist.ReduceOp.MIN)[0] == 1.0


def mean_over_ranks(values: dict) -> dict:
    """{key: float} averaged over the ranks (the same dict in one process)."""
    if not _active():
        return values
    import torch.distributed as dist

    keys = list(values)
    sums = _reduce([float(values[k]) for k in keys], dist.ReduceOp.SUM)
    n = dist.get_world_size()
    return {k: s / n for k, s in zip(keys, sums)}


def max_over_ranks(value: float) -> float:
    if not _active():
        return value
    import torch.distributed as dist

    return _reduce([float(value)], dist.ReduceOp.MAX)[0]


def batch_share(n_items: int, batch_size: int, world: World) -> range:
    """The positions (of ``n_items``) rank ``world.rank`` takes when a list is
    split across the ranks in whole batches of ``batch_size``: contiguous,
    so each item lands in the batch it would have in one process, and the
    ranks' shares joined in rank order are the list in order."""
    n_batches = -(-n_items // batch_size)
    first = world.rank * n_batches // world.world_size
    last = (world.rank + 1) * n_batches // world.world_size
    return range(min(first * batch_size, n_items), min(last * batch_size, n_items))


def finish() -> None:
    """Leave the process group (at the end of a command)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
        _state["cpu_group"] = None


__all__ = [
    "SINGLE",
    "World",
    "all_true",
    "barrier",
    "batch_share",
    "broadcast",
    "current_world",
    "finish",
    "max_over_ranks",
    "mean_over_ranks",
    "process_device",
    "start",
    "world_from_env",
]
