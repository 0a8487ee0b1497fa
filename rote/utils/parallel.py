"""A small resumable batch runner.

A batch is a list of :class:`Task` objects, each naming the files it
produces. :func:`run_batch` skips tasks whose outputs all exist (so a job
killed half-way resumes where it stopped), runs the rest on a backend and
shows a tqdm progress bar. Task functions write their outputs with the
``atomic_*`` helpers of :mod:`rote.utils.atomic` (temp file in the same folder + ``os.replace``),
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

On a Ray cluster the tasks read and write files on the nodes they run on,
so inputs and outputs must be on a filesystem that every node mounts at the
same path as the driver. The backend checks it: every worker first looks
for the batch's ``inputs`` (a clear error names the node and the file it
cannot see), and an output that a worker wrote but the driver does not see
stops the batch. :attr:`BatchResult.nodes` records where each task ran.
"""

from __future__ import annotations

import concurrent.futures as cf
import inspect
import multiprocessing
import os
import time
import traceback
from collections.abc import Callable, Iterable, Sequence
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
    "add_backend_arguments",
    "register_backend",
    "run_batch",
]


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
    listed in `skipped`. `nodes` maps the key of every task that ran to the
    machine it ran on, for backends that spread over several (Ray: the
    node id); it is empty for the local backends."""

    results: dict = field(default_factory=dict)
    skipped: list = field(default_factory=list)
    nodes: dict = field(default_factory=dict)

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
# order (a backend that spreads over machines adds node=<where it ran>), and
# raising BatchError on the first failure. `workers` is None only for
# backends that size themselves (Ray: the cluster's CPUs). A backend whose
# workers may run on other machines takes an `inputs` keyword too: paths
# each worker must see before its first task (see run_batch).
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
    with cf.ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=initializer, initargs=initargs
    ) as pool:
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
        raise BackendUnavailable(
            "the 'ray' batch backend needs Ray, which is not installed: pip install 'rote[ray]' (or pip install ray)"
        ) from None
    return ray


class _RayWorker:
    """One Ray actor: checks that it sees the batch's inputs, runs the
    initializer once, then tasks one at a time."""

    def __init__(self, fn, initializer, initargs):
        self.fn = fn
        self.initializer = initializer
        self.initargs = initargs

    def setup(self, cwd: str, inputs: list) -> dict:
        import socket

        import ray

        here = {"node": ray.get_runtime_context().get_node_id(), "host": socket.gethostname()}
        missing = [p for p in inputs if not os.path.exists(p)]
        if missing:
            return {**here, "missing": missing}
        # Relative paths in the tasks mean what they mean to the driver
        # (where that folder exists here too, as on a shared filesystem).
        if os.path.isdir(cwd):
            os.chdir(cwd)
        if self.initializer is not None:
            _call_with_traceback(self.initializer, self.initargs)
        return {**here, "missing": []}

    def run(self, args, outputs):
        result = _call_with_traceback(self.fn, args)
        # Which outputs this node sees: the driver compares with its own view.
        return result, [os.path.exists(p) for p in outputs]


def _ray_failure(key, exc, finished):
    cause = getattr(exc, "cause", None) or exc
    details = getattr(cause, "rote_traceback", "") or str(exc)
    return BatchError(key, cause, details, finished)


def _check_reachable(address: str, timeout: float = 10.0) -> None:
    """A HOST:PORT (or ray://HOST:PORT) address that refuses connections is
    a clean error at once (Ray itself keeps retrying for minutes)."""
    import socket

    hostport = address[len("ray://") :] if address.startswith("ray://") else address
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        if address != "auto":
            raise BackendUnavailable(f"--address {address}: expected auto, HOST:PORT or ray://HOST:PORT")
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout).close()
    except OSError as exc:
        raise BackendUnavailable(
            f"cannot reach the Ray cluster at --address {address}: {exc} (is it running? "
            "`ray status` on the head node tells)"
        ) from None


def _ray_connect(ray, address, workers):
    import logging

    opts = {"include_dashboard": False, "logging_level": logging.WARNING, "log_to_driver": False}
    if not address:
        ray.init(num_cpus=workers or (os.cpu_count() or 1), **opts)
        return
    if str(address).startswith("ray://"):
        try:
            import grpc  # noqa: F401  (Ray Client's transport)
        except ImportError:
            raise BackendUnavailable(
                f"--address {address}: ray:// addresses go through Ray Client, which needs "
                "pip install 'ray[client]' (included in pip install 'rote[ray]')"
            ) from None
    _check_reachable(str(address))
    try:
        ray.init(address=address, **opts)
    except (ConnectionError, TimeoutError) as exc:
        raise BackendUnavailable(
            f"cannot reach the Ray cluster at --address {address}: {exc} (is it running? "
            "`ray status` on the head node tells; 'auto' joins the cluster this machine is a "
            "node of)"
        ) from None


# A network filesystem may show a file written on another node a little
# later (cached directory listings): how long an output that a worker wrote
# may stay invisible here before the batch stops as "no shared filesystem".
OUTPUT_GRACE_S = 60.0


def _check_outputs_seen(unseen: dict, grace: float, wait: bool = False) -> None:
    """Drop the outputs of `unseen` ({path: (task key, node, reported at)})
    that this machine sees now; raise if one has stayed invisible for more
    than `grace` seconds (with `wait`, poll until all are seen or that)."""
    while unseen:
        for p in [p for p in unseen if os.path.exists(p)]:
            del unseen[p]
        if not unseen:
            return
        path, (key, node, since) = min(unseen.items(), key=lambda kv: kv[1][2])
        if time.monotonic() - since > grace:
            raise FileNotFoundError(
                f"task {key!r} wrote {path} on Ray node {node[:12]}, but this machine does not see it "
                f"{grace:.0f} s later: the ray backend needs the outputs on a filesystem that every node mounts "
                "at the same path as this machine"
            )
        if not wait:
            return
        time.sleep(0.2)


def _ray(fn, tasks, workers, initializer, initargs, on_done, address=None, inputs=()) -> None:
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        _ray_connect(ray, address, workers)
        started = True
    actors = []
    try:
        if workers is None:
            workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
        n = max(1, min(int(workers), len(tasks)))
        remote_worker = ray.remote(num_cpus=1)(_RayWorker)
        actors = [remote_worker.remote(fn, initializer, initargs) for _ in range(n)]
        # Every actor checks the inputs on its node and runs the initializer
        # before any task is sent.
        cwd, paths = os.getcwd(), [os.path.abspath(p) for p in inputs]
        node_of = {}
        for actor, ref in [(a, a.setup.remote(cwd, paths)) for a in actors]:
            try:
                info = ray.get(ref)
            except Exception as exc:
                raise _ray_failure("worker set-up (the batch's initializer)", exc, 0) from exc
            if info["missing"]:
                raise FileNotFoundError(
                    f"Ray node {info['node'][:12]} (host {info['host']}) cannot see {info['missing'][0]}"
                    + (f" (and {len(info['missing']) - 1} more input(s))" if len(info["missing"]) > 1 else "")
                    + ": the ray backend needs the data on a filesystem that every node of the cluster mounts at "
                    "the same path as this machine"
                )
            node_of[actor] = info["node"]
        queue = list(reversed(tasks))
        pending = {}
        unseen = {}  # outputs a worker wrote that this machine has not seen yet

        def submit(actor):
            if queue:
                task = queue.pop()
                pending[actor.run.remote(task.args, [str(p) for p in task.outputs])] = (task, actor)

        for actor in actors:  # two in flight per actor hide the round trip
            submit(actor)
            submit(actor)
        finished = 0
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            task, actor = pending.pop(ref)
            try:
                result, seen = ray.get(ref)
            except Exception as exc:
                raise _ray_failure(task.key, exc, finished) from exc
            for p, there in zip(task.outputs, seen):
                if there:
                    unseen.setdefault(str(p), (task.key, node_of[actor], time.monotonic()))
            finished += 1
            on_done(task, result, node=node_of[actor])
            submit(actor)
            _check_outputs_seen(unseen, grace=OUTPUT_GRACE_S)
        _check_outputs_seen(unseen, grace=OUTPUT_GRACE_S, wait=True)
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
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help=workers_help or "worker processes (default: the CPU count; with Ray, the cluster's CPUs)",
    )
    parser.add_argument(
        "--backend",
        choices=sorted(BACKENDS),
        default=None,
        help="where tasks run: process (a local process pool, the default), ray (a Ray cluster, "
        "see --address; needs pip install 'rote[ray]') or serial (this process)",
    )
    parser.add_argument(
        "--address",
        default=None,
        help="with --backend ray: the cluster to join (auto: the cluster this machine is a node "
        "of; HEAD:6379; or ray://HEAD:10001 through Ray Client); default: start a local Ray "
        "instance for this run. The nodes must see the data at the same paths as this machine",
    )


def run_batch(
    fn: Callable[..., Any],
    tasks: Iterable[Task],
    *,
    workers: int | None = None,
    backend: str | None = None,
    initializer: Callable | None = None,
    initargs: tuple = (),
    desc: str = "",
    progress: bool = True,
    on_result: Callable[[Task, Any], None] | None = None,
    backend_options: dict | None = None,
    inputs: Sequence = (),
) -> BatchResult:
    """Run ``fn(*task.args)`` for every task whose outputs are not all there.

    `workers`: processes for the "process" backend (default: the CPU count);
    1 runs serially in this process. `backend`: a name in :data:`BACKENDS`
    (default "serial" for one worker, else "process"). `initializer(*initargs)`
    runs once per worker before its first task (e.g. to load a shared world).
    `on_result(task, result)` is called in this process as tasks finish.
    `backend_options`: extra keyword arguments of the backend (for "ray":
    ``address``, the cluster to join; default a local instance).
    `inputs`: files or folders the tasks read; a backend whose workers may
    run on other machines (Ray) checks on every worker that they are there
    before the first task, so that data missing from a node's filesystem is
    a clear error rather than a failure deep inside a task.
    """
    tasks = list(tasks)
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    if workers is None and backend != "ray":
        workers = os.cpu_count() or 1
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if backend is None:
        backend = "serial" if workers == 1 else "process"
    if backend not in BACKENDS:
        raise ValueError(f"unknown batch backend {backend!r}; known: {', '.join(sorted(BACKENDS))}")
    options = dict(backend_options or {})
    if options and backend in ("serial", "process", "thread"):
        raise ValueError(
            f"backend options ({', '.join(sorted(options))}) apply to the ray backend only, not {backend!r}"
        )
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

    bar = tqdm(
        total=len(tasks),
        initial=len(out.skipped),
        desc=desc or None,
        unit="task",
        disable=not progress,
        dynamic_ncols=True,
    )

    def on_done(task, result, node=None):
        out.results[task.key] = result
        if node is not None:
            out.nodes[task.key] = node
        if on_result is not None:
            on_result(task, result)
        bar.update(1)

    try:
        n = None if workers is None else min(int(workers), len(todo))
        run = BACKENDS[backend]
        if inputs and "inputs" in inspect.signature(run).parameters:
            options["inputs"] = [str(p) for p in inputs]
        run(fn, todo, n, initializer, initargs, on_done, **options)
    finally:
        bar.close()
    return out
