"""A small resumable batch runner and atomic file writes.

A batch is a list of :class:`Task` objects, each naming the files it
produces. :func:`run_batch` skips tasks whose outputs all exist (so a job
killed half-way resumes where it stopped), runs the rest on a backend and
shows a tqdm progress bar. Task functions write their outputs with the
``atomic_*`` helpers below (temp file in the same folder + ``os.replace``),
so a crash never leaves a half-written output that would later be mistaken
for a finished one.

Backends are plain functions registered in :data:`BACKENDS` under a name:
``"serial"`` (in this process; any callable), ``"thread"`` (a thread pool
in this process, for tasks whose heavy part releases the GIL, as rote's C++
core does; any callable), ``"process"`` (a local
process pool; the task function and its arguments must be picklable, i.e.
module-level functions) and ``"ray"`` (actors on a Ray cluster, or on a
local Ray instance started for the batch; Ray is the optional extra
``pip install 'rote[ray]'``). Another backend is one more function with the
same signature, added with :func:`register_backend`; callers do not change.
Backend options (the Ray cluster's ``address``) go through
``run_batch(..., backend_options={...})``; :func:`add_backend_arguments`
gives a command line the matching ``--workers/--backend/--address`` flags.
"""

from __future__ import annotations

import concurrent.futures as cf
import io
import multiprocessing
import os
import tempfile
import traceback
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BACKENDS",
    "BackendUnavailable",
    "BatchError",
    "BatchResult",
    "Task",
    "atomic_open",
    "atomic_save_npy",
    "atomic_write_bytes",
    "atomic_write_text",
    "add_backend_arguments",
    "register_backend",
    "run_batch",
]


# --------------------------------------------------------------------------- atomic writes


@contextmanager
def atomic_open(path, mode: str = "wb"):
    """Open a temp file next to `path` for writing; on a clean exit it
    replaces `path` in one step (``os.replace``), on an exception it is
    removed and `path` is left as it was."""
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_open writes only ('wb' or 'w'), got mode {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_bytes(path, data: bytes) -> Path:
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path, text: str) -> Path:
    # Bytes, not text mode: the same newlines on every platform.
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_npy(path, array) -> Path:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array), allow_pickle=False)
    return atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------- tasks and backends


@dataclass
class Task:
    """One unit of work: ``fn(*args)`` writes `outputs`.

    `key` names the task in progress and error messages. A task with no
    outputs always runs.
    """

    key: str
    args: tuple = ()
    outputs: Sequence = field(default_factory=tuple)

    def done(self) -> bool:
        return bool(self.outputs) and all(Path(p).exists() for p in self.outputs)


@dataclass
class BatchResult:
    """What :func:`run_batch` did. `results` maps the key of every task that
    ran to its return value; skipped tasks (outputs already there) are
    listed in `skipped`."""

    results: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)

    @property
    def ran(self) -> list:
        return list(self.results)


class BatchError(RuntimeError):
    """A task failed. Outputs of the tasks that finished are kept; running
    the batch again resumes with the unfinished ones."""

    def __init__(self, key: str, cause: BaseException, details: str, finished: int):
        super().__init__(
            f"task {key!r} failed: {type(cause).__name__}: {cause}\n"
            f"({finished} finished task(s) kept their outputs; run again to resume)\n{details}"
        )
        self.key = key
        self.cause = cause


class BackendUnavailable(ValueError):
    """A backend cannot run here (e.g. Ray is not installed). A ValueError,
    so that the command line reports it as a clean error."""


# A backend: (fn, tasks, workers, initializer, initargs, on_done, **options)
# -> None, calling on_done(task, result) once per finished task, in any
# order, and raising BatchError on the first failure. `workers` is None only
# for backends that size themselves (Ray: the cluster's CPUs).
Backend = Callable[..., None]
BACKENDS: dict[str, Backend] = {}


def register_backend(name: str, backend: Backend) -> None:
    BACKENDS[name] = backend


def _serial(fn, tasks, workers, initializer, initargs, on_done) -> None:
    if initializer is not None:
        initializer(*initargs)
    finished = 0
    for task in tasks:
        try:
            result = fn(*task.args)
        except Exception as exc:
            raise BatchError(task.key, exc, traceback.format_exc(), finished) from exc
        finished += 1
        on_done(task, result)


def _call_with_traceback(fn, args):
    # Worker side: ship the formatted traceback back with the exception.
    try:
        return fn(*args)
    except Exception as exc:
        exc.rote_traceback = traceback.format_exc()
        raise


def _process(fn, tasks, workers, initializer, initargs, on_done) -> None:
    # 'spawn': workers start clean (no inherited threads from OpenMP, TBB or
    # Open3D, which make fork unsafe).
    ctx = multiprocessing.get_context("spawn")
    finished = 0
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=initializer,
                                initargs=initargs) as pool:
        futures = {pool.submit(_call_with_traceback, fn, task.args): task for task in tasks}
        try:
            for fut in cf.as_completed(futures):
                task = futures[fut]
                try:
                    result = fut.result()
                except Exception as exc:
                    raise BatchError(task.key, exc, getattr(exc, "rote_traceback", ""), finished) from exc
                finished += 1
                on_done(task, result)
        except BaseException:
            for f in futures:
                f.cancel()
            raise


# --------------------------------------------------------------------------- Ray


def _import_ray():
    try:
        import ray
    except ImportError:
        raise BackendUnavailable("the 'ray' batch backend needs Ray, which is not installed: "
                                 "pip install 'rote[ray]' (or pip install ray)") from None
    return ray


class _RayWorker:
    """One Ray actor: runs the initializer once, then tasks one at a time."""

    def __init__(self, fn, initializer, initargs):
        if initializer is not None:
            initializer(*initargs)
        self.fn = fn

    def run(self, args):
        return _call_with_traceback(self.fn, args)


def _ray(fn, tasks, workers, initializer, initargs, on_done, address=None) -> None:
    import logging

    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        opts = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
        if address:
            ray.init(address=address, **opts)
        else:
            ray.init(num_cpus=workers or (os.cpu_count() or 1), **opts)
        started = True
    actors = []
    try:
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        n = max(1, min(int(workers), len(tasks)))
        remote_worker = ray.remote(num_cpus=1)(_RayWorker)
        actors = [remote_worker.remote(fn, initializer, initargs) for _ in range(n)]
        queue = list(reversed(tasks))
        pending = {}

        def submit(actor):
            if queue:
                task = queue.pop()
                pending[actor.run.remote(task.args)] = (task, actor)

        for actor in actors:  # two in flight per actor hide the round trip
            submit(actor)
            submit(actor)
        finished = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            task, actor = pending.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as exc:
                cause = getattr(exc, "cause", None) or exc
                details = getattr(cause, "rote_traceback", "") or str(exc)
                raise BatchError(task.key, cause, details, finished) from exc
            finished += 1
            on_done(task, result)
            submit(actor)
    finally:
        for actor in actors:
            try:
                ray.kill(actor)
            except Exception:
                pass
        if started:
            ray.shutdown()


def _threads(fn, tasks, workers, initializer, initargs, on_done) -> None:
    # For tasks whose heavy part releases the GIL (rote's C++ core does):
    # they share this process's memory (one big index, say) at no cost.
    if initializer is not None:
        initializer(*initargs)
    finished = 0
    with cf.ThreadPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(fn, *task.args): task for task in tasks}
        try:
            for fut in cf.as_completed(futures):
                task = futures[fut]
                try:
                    result = fut.result()
                except Exception as exc:
                    details = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
                    raise BatchError(task.key, exc, details, finished) from exc
                finished += 1
                on_done(task, result)
        except BaseException:
            for f in futures:
                f.cancel()
            raise


register_backend("serial", _serial)
register_backend("thread", _threads)
register_backend("process", _process)
register_backend("ray", _ray)


def add_backend_arguments(parser, *, workers_help: str | None = None) -> None:
    """``--workers N``, ``--backend {process,ray,serial}`` and ``--address
    ADDR`` for a command that runs a batch; read them back with
    ``run_batch(..., workers=args.workers, backend=args.backend,
    backend_options={"address": args.address} if args.address else None)``."""
    parser.add_argument("--workers", type=int, default=None,
                        help=workers_help or "worker processes (default: the CPU count; with Ray, the cluster's CPUs)")
    parser.add_argument("--backend", choices=sorted(BACKENDS), default=None,
                        help="where tasks run: process (a local process pool, the default), ray (a Ray cluster, "
                             "see --address; needs pip install 'rote[ray]') or serial (this process)")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: the cluster to join (e.g. auto, or ray://HEAD:10001); "
                             "default: start a local Ray instance for this run")


def run_batch(fn: Callable[..., Any], tasks: Iterable[Task], *, workers: int | None = None, backend: str | None = None,
              initializer: Callable | None = None, initargs: tuple = (), desc: str = "", progress: bool = True,
              on_result: Callable[[Task, Any], None] | None = None,
              backend_options: dict | None = None) -> BatchResult:
    """Run ``fn(*task.args)`` for every task whose outputs are not all there.

    `workers`: processes for the "process" backend (default: the CPU count);
    1 runs serially in this process. `backend`: a name in :data:`BACKENDS`
    (default "serial" for one worker, else "process"). `initializer(*initargs)`
    runs once per worker before its first task (e.g. to load a shared world).
    `on_result(task, result)` is called in this process as tasks finish.
    `backend_options`: extra keyword arguments of the backend (for "ray":
    ``address``, the cluster to join; default a local instance).
    """
    tasks = list(tasks)
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    if workers is None and backend != "ray":
        workers = os.cpu_count() or 1
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer))
                                or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if backend is None:
        backend = "serial" if workers == 1 else "process"
    if backend not in BACKENDS:
        raise ValueError(f"unknown batch backend {backend!r}; known: {', '.join(sorted(BACKENDS))}")
    options = dict(backend_options or {})
    if options and backend in ("serial", "process", "thread"):
        raise ValueError(f"backend options ({', '.join(sorted(options))}) apply to the ray backend only, "
                         f"not {backend!r}")
    if backend == "ray":
        bad = sorted(set(options) - {"address"})
        if bad:
            raise ValueError(f"unknown ray backend option(s): {', '.join(bad)} (known: address)")
        _import_ray()  # a clear message before any work

    out = BatchResult()
    todo = []
    for task in tasks:
        (out.skipped if task.done() else todo).append(task)
    if not todo:
        return out

    from tqdm import tqdm

    bar = tqdm(total=len(tasks), initial=len(out.skipped), desc=desc or None, unit="task", disable=not progress,
               dynamic_ncols=True)

    def on_done(task, result):
        out.results[task.key] = result
        if on_result is not None:
            on_result(task, result)
        bar.update(1)

    try:
        n = None if workers is None else min(int(workers), len(todo))
        BACKENDS[backend](fn, todo, n, initializer, initargs, on_done, **options)
    finally:
        bar.close()
    return out
