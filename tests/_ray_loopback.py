"""A two-node Ray cluster on this machine, started the way a real one is:
``ray start --head`` and ``ray start --address HEAD`` as separate
processes, one CPU each. For the Ray tests and benchmarks/bench_ray_cluster.py.

Each node runs ``ray start --block`` in a process group of its own, so
that stopping the cluster signals exactly the processes started here (Ray
binds every process of a node to its ``ray start``); ``ray stop`` is never
used, as it would stop every Ray instance on the machine. The processes
inherit this process's environment, so the Ray workers import rote from
where this process does. Ray 2.61 and later require a token on every
cluster: the nodes get a fresh one in RAY_AUTH_TOKEN, and while the cluster
runs so does this process's environment (the drivers: this process and the
commands it starts).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STARTED = "Ray runtime started"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ports() -> list:
    names = [
        "node-manager-port",
        "object-manager-port",
        "dashboard-agent-listen-port",
        "dashboard-agent-grpc-port",
        "metrics-export-port",
        "runtime-env-agent-port",
    ]
    return [f"--{n}={_free_port()}" for n in names]


class LoopbackCluster:
    """``with LoopbackCluster() as c:`` -- a head and `workers` worker nodes
    of `cpus` CPUs each; ``c.address`` is the head's GCS address
    (HOST:PORT) to give ``ray.init`` or ``--address``."""

    def __init__(
        self,
        workers: int = 1,
        cpus: int = 1,
        object_store_mb: int = 80,
        nice: int = 19,
        timeout: float = 180.0,
        grace: float = 3.0,
        client: bool = False,
    ):
        self.n_workers, self.cpus, self.timeout, self.grace = workers, cpus, timeout, grace
        # client: the head also serves Ray Client (needs grpcio) at ray://127.0.0.1:client_port.
        self.client_port = _free_port() if client else None
        self.object_store = object_store_mb * 2**20
        self.nice = nice
        # Short: Ray's unix sockets live under it (paths of at most 107 bytes).
        self.tmp = Path(tempfile.mkdtemp(prefix="rote-ray-", dir="/tmp"))
        self.procs: list = []
        self.port = _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.token = secrets.token_hex(16)
        self._saved_token = None

    def _launch(self, name: str, args: list) -> None:
        cmd = [
            sys.executable,
            "-m",
            "ray.scripts.scripts",
            "start",
            *args,
            "--num-cpus",
            str(self.cpus),
            "--object-store-memory",
            str(self.object_store),
            "--node-ip-address",
            "127.0.0.1",
            "--disable-usage-stats",
            "--include-log-monitor",
            "false",
            "--block",
        ]
        if self.nice:
            cmd = ["nice", "-n", str(self.nice), *cmd]
        env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", RAY_AUTH_TOKEN=self.token)
        with open(self.tmp / f"{name}.log", "w") as log:
            proc = subprocess.Popen(
                cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True
            )
        self.procs.append((name, proc))

    def _wait(self, name: str, proc, ready, deadline: float) -> None:
        while not ready():
            if proc.poll() is not None or time.monotonic() > deadline:
                tail = (self.tmp / f"{name}.log").read_text(errors="replace")[-3000:]
                raise RuntimeError(
                    f"`ray start` of the {name} node "
                    f"{'exited' if proc.poll() is not None else 'did not start in time'}:\n{tail}"
                )
            time.sleep(0.2)

    def _started(self, name: str) -> bool:
        return STARTED in (self.tmp / f"{name}.log").read_text(errors="replace")

    def _gcs_listening(self) -> bool:
        try:
            socket.create_connection(("127.0.0.1", self.port), timeout=1).close()
            return True
        except OSError:
            return False

    def start(self, attempts: int = 2) -> LoopbackCluster:
        """Start the head, and the workers as soon as the head's GCS listens
        (they finish starting alongside the head). A node gives up when its
        raylet has not registered within Ray's fixed 30 s, which happens on
        an overloaded machine: then everything is stopped and started again,
        up to `attempts` times."""
        for attempt in range(attempts):
            try:
                return self._start_once()
            except RuntimeError:
                if attempt == attempts - 1:
                    raise
                self.tmp = Path(tempfile.mkdtemp(prefix="rote-ray-", dir="/tmp"))
                self.port = _free_port()
                self.address = f"127.0.0.1:{self.port}"
                if self.client_port:
                    self.client_port = _free_port()
        raise AssertionError("not reached")

    def _start_once(self) -> LoopbackCluster:
        deadline = time.monotonic() + self.timeout
        try:
            self._launch(
                "head",
                [
                    "--head",
                    f"--port={self.port}",
                    "--temp-dir",
                    str(self.tmp),
                    "--include-dashboard",
                    "false",
                    *_ports(),
                    *([f"--ray-client-server-port={self.client_port}"] if self.client_port else []),
                ],
            )
            self._wait("head", self.procs[0][1], self._gcs_listening, deadline)
            for i in range(self.n_workers):
                self._launch(f"worker{i}", [f"--address={self.address}", *_ports()])
            for name, proc in self.procs:
                self._wait(name, proc, lambda n=name: self._started(n), deadline)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the nodes started here (workers first), by process group."""
        for name, proc in reversed(self.procs):
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for name, proc in reversed(self.procs):
            try:
                proc.wait(timeout=self.grace)
            except subprocess.TimeoutExpired:
                pass
            try:  # whatever of the node is left (or all of it, past the grace time)
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=30)
        self.procs = []
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> LoopbackCluster:
        self._saved_token = os.environ.get("RAY_AUTH_TOKEN")
        os.environ["RAY_AUTH_TOKEN"] = self.token
        try:
            return self.start()
        except BaseException:
            self._restore_token()
            raise

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            self._restore_token()

    def _restore_token(self) -> None:
        if self._saved_token is None:
            os.environ.pop("RAY_AUTH_TOKEN", None)
        else:
            os.environ["RAY_AUTH_TOKEN"] = self._saved_token
