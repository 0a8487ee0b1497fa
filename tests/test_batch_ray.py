"""The Ray batch backend on a two-node Ray cluster started on this machine
(a head and a worker node of one CPU each, started with `ray start` as on
real machines, see _ray_loopback.py): the PP-score job, refine and an
import give the same bytes as the local backends with their tasks on both
nodes, errors are clean, and a killed job, run again, redoes only the
unfinished tasks. One cluster serves the whole module (Ray starts slowly)."""

import logging
import os
import pickle
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rote.utils.atomic import atomic_save_npy
from rote.utils.parallel import BackendUnavailable, Task, _check_outputs_seen, run_batch


def test_missing_ray_gives_a_clear_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # "import ray" now fails
    with pytest.raises(BackendUnavailable, match=r"pip install 'rote\[ray\]'"):
        run_batch(print, [], backend="ray")
    with pytest.raises(ValueError, match="ray backend only"):
        run_batch(print, [], backend="process", backend_options={"address": "auto"})


def test_outputs_a_worker_wrote_must_reach_the_driver(tmp_path):
    here, gone = tmp_path / "here.npy", tmp_path / "gone.npy"
    here.write_bytes(b"x")
    now = time.monotonic()
    unseen = {str(here): ("t0", "a" * 56, now), str(gone): ("t1", "b" * 56, now - 1.0)}
    _check_outputs_seen(unseen, grace=5.0)  # within the grace time: no error yet
    assert list(unseen) == [str(gone)]
    with pytest.raises(
        FileNotFoundError,
        match=r"task 't1' wrote .*gone\.npy on Ray node b{12}, but this machine "
        r"does not see it .*same path",
    ):
        _check_outputs_seen(unseen, grace=0.5)
    # A file that shows up late (a network filesystem's cache) is waited for.
    late = {str(gone): ("t1", "b" * 56, time.monotonic())}
    threading.Timer(0.5, gone.write_bytes, (b"y",)).start()
    _check_outputs_seen(late, grace=10.0, wait=True)
    assert not late


def test_commands_take_the_ray_flags(tmp_path, capsys):
    from rote.apps.cli import build_parser, main

    parser = build_parser()
    for argv in (
        ["ppscore", "DATA", "--mode", "window"],
        ["refine", "--detections", "DETS", "--dataset", "DATA", "--out", "x.pkl"],
        ["import", "nuscenes", "SRC", "--out", "DST"],
    ):
        args = parser.parse_args([*argv, "--backend", "ray", "--address", "ray://head:10001", "--workers", "8"])
        assert (args.backend, args.address, args.workers) == ("ray", "ray://head:10001", 8)
    assert main(["import", "nuscenes", str(tmp_path), "--out", str(tmp_path / "o"), "--address", "auto"]) == 2
    assert "--address is the Ray cluster to join: give it with --backend ray" in capsys.readouterr().err


def test_unreachable_cluster_is_a_clean_error():
    pytest.importorskip("ray")
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.monotonic()
    with pytest.raises(BackendUnavailable, match=f"cannot reach the Ray cluster at --address 127.0.0.1:{port}"):
        run_batch(
            len, [Task("a", ((1,),))], backend="ray", backend_options={"address": f"127.0.0.1:{port}"}, progress=False
        )
    assert time.monotonic() - t0 < 30
    with pytest.raises(BackendUnavailable, match="expected auto, HOST:PORT or ray://HOST:PORT"):
        run_batch(
            len, [Task("a", ((1,),))], backend="ray", backend_options={"address": "head-without-port"}, progress=False
        )


ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'rote[ray]'); the Ray backend is untested")


# Ray Client (ray:// addresses): tested with ROTE_SLOW=1 where grpcio is installed.
try:
    import grpc  # noqa: F401

    CLIENT = os.environ.get("ROTE_SLOW") == "1"
except ImportError:
    CLIENT = False
CLUSTER = {}


@pytest.fixture(scope="module")
def cluster():
    """The two-node cluster; this process is a driver on it."""
    from _ray_loopback import LoopbackCluster

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    with LoopbackCluster(workers=1, cpus=1, client=CLIENT) as c:
        CLUSTER["client_port"] = c.client_port
        ray.init(address=c.address, log_to_driver=False, logging_level=logging.WARNING)
        try:
            deadline = time.monotonic() + 120
            while sum(n["Alive"] for n in ray.nodes()) < 2:
                assert time.monotonic() < deadline, "the worker node did not join"
                time.sleep(0.2)
            assert ray.cluster_resources().get("CPU") == 2
            yield c.address
        finally:
            ray.shutdown()


@pytest.fixture(scope="module")
def world():
    """The importer tests' simulated world (made once per session) with its
    map-mode PP-scores (ppscore_map/) and noisy detections."""
    from _import_layouts import world as simulated
    from _import_layouts import world_ppscores

    from rote.data import KittiDataset
    from rote.sim.noisy_detector import NoisyDetector

    root = simulated()
    world_ppscores(root)
    ds = KittiDataset(root)
    return ds, NoisyDetector(seed=5).detect_all(ds)


PP = {"ppscore_dir": "ppscore_map"}


def _files(root: Path) -> dict:
    """Every file under root: relative path -> bytes (a link: its target)."""
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_symlink():
            out[str(p.relative_to(root))] = ("link", os.readlink(p))
        elif p.is_file():
            out[str(p.relative_to(root))] = p.read_bytes()
    return out


def _ppscore_on_ray(root, address: str, cwd):
    """`rote ppscore ROOT --mode window --split some` on the Ray cluster at
    `address`, from a driver process of its own (as on a cluster)."""
    cmd = [sys.executable, "-m", "rote", "ppscore", str(root), "--mode", "window", "--split", "some"]
    return subprocess.run(
        [*cmd, "--backend", "ray", "--address", address, "--no-progress"],
        cwd=cwd,
        env=dict(os.environ, RAY_USAGE_STATS_ENABLED="0"),
        capture_output=True,
        text=True,
        timeout=600,
    )


def test_ppscore_command_on_two_nodes_matches_this_process(cluster, world, tmp_path):
    from rote.method.ppscore_job import run_ppscore_job

    ds, _ = world
    some = ds.frame_ids[::3][:12]  # a dozen scans spread over the traversals keep it short
    roots = {}
    for name in ("pool", "ray"):
        roots[name] = tmp_path / name
        shutil.copytree(ds.root, roots[name], ignore=shutil.ignore_patterns("ppscore*"))
        (roots[name] / "ImageSets" / "some.txt").write_text("".join(f"{f}\n" for f in some))
    run_ppscore_job(
        roots["pool"], mode="window", split="some", workers=1, backend="serial", progress=False, report=False
    )
    # The command line, as on a cluster: a driver of its own joins through --address.
    r = _ppscore_on_ray(roots["ray"], cluster, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    pool = {k: v for k, v in _files(roots["pool"] / "ppscore").items() if k != "report.json"}
    on_ray = {k: v for k, v in _files(roots["ray"] / "ppscore").items() if k != "report.json"}
    assert sum(k.endswith(".npy") for k in pool) == len(some) and pool.keys() == on_ray.keys()
    assert [k for k in pool if pool[k] != on_ray[k]] == []  # byte for byte
    n = sum(k.endswith(".npy") for k in pool)
    assert f"on Ray: {n} scan(s) computed on 2 node(s)" in r.stdout, r.stdout


@pytest.mark.skipif(not CLIENT, reason="Ray Client: set ROTE_SLOW=1 (and install grpcio, in the ray extra)")
def test_ppscore_through_ray_client(cluster, world, tmp_path):
    ds, _ = world
    some = ds.frame_ids[1::3][:6]
    root = tmp_path / "client"
    shutil.copytree(ds.root, root, ignore=shutil.ignore_patterns("ppscore*"))
    (root / "ImageSets" / "some.txt").write_text("".join(f"{f}\n" for f in some))
    address = f"ray://127.0.0.1:{CLUSTER['client_port']}"
    r = _ppscore_on_ray(root, address, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "on Ray: 6 scan(s) computed on 2 node(s)" in r.stdout, r.stdout
    from rote.method.ppscore_job import run_ppscore_job

    here = run_ppscore_job(root, mode="window", split="some", output="here", workers=1, progress=False, report=False)
    for f in some:
        assert (root / "ppscore" / f"{f}.npy").read_bytes() == (here.output / f"{f}.npy").read_bytes()


def test_refine_on_two_nodes_matches_the_process_pool(cluster, world, tmp_path):
    from rote.method.refine import refine

    ds, dets = world
    local = refine(dets, ds, workers=2, backend="process", chunk_size=6, progress=False, **PP)
    on_ray = refine(dets, ds, backend="ray", chunk_size=6, progress=False, work_dir=tmp_path / "work", **PP)
    assert len(local) > 10 and sum(len(d["name"]) for d in local) > 0
    assert pickle.dumps(list(on_ray)) == pickle.dumps(list(local))
    assert on_ray.report.counts == local.report.counts and on_ray.report.quality == local.report.quality
    assert on_ray.report.timings["chunks_computed"] == -(-len(dets) // 6)
    assert on_ray.report.timings["ray_nodes"] == 2 and "ray_nodes" not in local.report.timings
    # Run again on the same work folder: everything is resumed, nothing recomputed.
    again = refine(dets, ds, workers=2, backend="ray", chunk_size=6, progress=False, work_dir=tmp_path / "work", **PP)
    assert again.report.timings["chunks_resumed"] == -(-len(dets) // 6)
    assert again.report.timings["chunks_computed"] == 0
    assert pickle.dumps(list(again)) == pickle.dumps(list(local))


def test_import_on_two_nodes_matches_threads(cluster, world, tmp_path):
    from _import_layouts import write_tables

    from rote.data.importers import import_dataset

    ds, _ = world
    src = tmp_path / "src"
    write_tables(ds.root, src, "nuscenes")  # points to convert: the heavy part runs on the workers
    local = import_dataset("nuscenes", src, tmp_path / "threads", workers=2, progress=False)
    on_ray = import_dataset("nuscenes", src, tmp_path / "ray", backend="ray", progress=False)
    assert local.written == on_ray.written > 20 and not local.nodes
    assert sorted(on_ray.nodes) == sorted(f"{i:06d}" for i in range(on_ray.written))
    assert len(set(on_ray.nodes.values())) == 2
    a, b = _files(tmp_path / "threads"), _files(tmp_path / "ray")
    assert sum(k.startswith("label_2/") for k in a) > 10 and a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    with pytest.raises(ValueError, match="backend 'serial', 'thread' or 'ray', not 'process'"):
        import_dataset("nuscenes", src, tmp_path / "pool", backend="process", progress=False)


def test_a_node_that_cannot_see_an_input(cluster, tmp_path):
    missing = tmp_path / "not-on-any-node" / "000000.bin"
    with pytest.raises(
        FileNotFoundError,
        match=r"Ray node \w{12} \(host .*\) cannot see .*not-on-any-node.*000000"
        r"\.bin: the ray backend needs the data on a filesystem that every "
        r"node of the cluster mounts at the same path",
    ):
        run_batch(len, [Task("a", ((1,),))], backend="ray", inputs=[tmp_path, missing], progress=False)


def test_errors_from_ray_workers_are_clean(cluster, world, tmp_path):
    from rote.data import KittiDataset
    from rote.method.refine import refine

    ds, dets = world
    root = tmp_path / "copy"
    shutil.copytree(ds.root, root)
    victim = sorted((root / "ppscore_map").glob("*.npy"))[5]
    tau = np.load(victim)
    tau[0] = np.nan
    np.save(victim, tau)
    with pytest.raises(ValueError, match="non-finite PP-score"):
        refine(dets, KittiDataset(root), workers=2, backend="ray", chunk_size=6, progress=False, **PP)


SCRIPT = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from rote.utils.atomic import atomic_save_npy
    from rote.utils.parallel import Task, run_batch

    def work(i, path):
        time.sleep(0.25)
        atomic_save_npy(path, np.full(1000, i, np.int64))
        return i

    if __name__ == "__main__":
        out, address = sys.argv[1], sys.argv[2]
        tasks = [Task(f"t{i}", (i, f"{out}/{i:03d}.npy"), [f"{out}/{i:03d}.npy"]) for i in range(24)]
        res = run_batch(work, tasks, workers=2, backend="ray", backend_options={"address": address},
                        progress=False)
        print(json.dumps({"ran": sorted(res.ran), "skipped": sorted(t.key for t in res.skipped)}))
""")


def test_killed_ray_job_redoes_only_unfinished_tasks(cluster, tmp_path):
    script = tmp_path / "job.py"
    script.write_text(SCRIPT)
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0")
    proc = subprocess.Popen(
        [sys.executable, str(script), str(out), cluster],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 240
    while len(list(out.glob("*.npy"))) < 4:
        assert proc.poll() is None, proc.stderr.read()
        assert time.time() < deadline, "the job made no progress"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(1.0)  # let actors of the dead driver finish or die
    done_before = sorted(p.name for p in out.glob("*.npy"))
    assert 4 <= len(done_before) < 24
    # Run again (from this process, a driver on the cluster already): the same
    # tasks and outputs, written by a function of rote's own.
    tasks = [
        Task(f"t{i}", (out / f"{i:03d}.npy", np.full(1000, i, np.int64)), [out / f"{i:03d}.npy"]) for i in range(24)
    ]
    res = run_batch(atomic_save_npy, tasks, workers=2, backend="ray", progress=False)
    finished = {f"t{int(n[:3])}" for n in done_before}
    assert {t.key for t in res.skipped} >= finished  # nothing finished is redone
    assert len(res.ran) + len(res.skipped) == 24 and len(res.ran) <= 24 - len(done_before)
    assert len(set(res.nodes.values())) == 2 or len(res.ran) < 4  # two actors, two tasks in flight each
    for i in range(24):
        np.testing.assert_array_equal(np.load(out / f"{i:03d}.npy"), np.full(1000, i))


def test_ppscore_map_mode_refuses_a_backend(world):
    from rote.method.ppscore_job import run_ppscore_job

    ds, _ = world
    with pytest.raises(ValueError, match="map mode runs in this process"):
        run_ppscore_job(ds.root, mode="map", backend="ray", progress=False)
