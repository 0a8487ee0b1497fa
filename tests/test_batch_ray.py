"""The Ray batch backend on a local Ray instance with two workers: the same
output as the local process pool, and a killed job, run again, redoes only
the unfinished tasks."""

import dataclasses
import json
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from rote.batch import BackendUnavailable, run_batch

import rote

# Where the imported rote lives (the installed package in CI, the source
# tree in development): Ray workers and subprocesses must import the same.
ROOT = Path(rote.__file__).resolve().parents[1]


def test_missing_ray_gives_a_clear_message(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # "import ray" now fails
    with pytest.raises(BackendUnavailable, match=r"pip install 'rote\[ray\]'"):
        run_batch(print, [], backend="ray")
    with pytest.raises(ValueError, match="ray backend only"):
        run_batch(print, [], backend="process", backend_options={"address": "auto"})


ray = pytest.importorskip("ray", reason="Ray is not installed (pip install 'rote[ray]'); the Ray backend is untested")


@pytest.fixture(scope="module")
def cluster():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": str(ROOT)}})
    try:
        yield ray.get_runtime_context().gcs_address
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from rote.data import KittiDataset
    from rote.jobs.ppscore import run_ppscore_job
    from rote.sim import get_preset, simulate
    from rote.sim.noisy_detector import NoisyDetector

    root = tmp_path_factory.mktemp("lyft-ray") / "lyft"
    p = get_preset("lyft-like")
    simulate(root, p, traversals=3, route_length=80, workers=1, progress=False, seed=3,
             lidar=dataclasses.replace(p.lidar, azimuth_steps=720))
    run_ppscore_job(root, progress=False, report=False)
    ds = KittiDataset(root)
    return ds, NoisyDetector(seed=5).detect_all(ds)


def test_refine_on_ray_matches_the_process_pool(cluster, world, tmp_path):
    from rote.refine import refine

    ds, dets = world
    local = refine(dets, ds, workers=2, backend="process", chunk_size=6, progress=False)
    on_ray = refine(dets, ds, workers=2, backend="ray", chunk_size=6, progress=False,
                    work_dir=tmp_path / "work")
    assert len(local) > 10 and sum(len(d["name"]) for d in local) > 0
    assert pickle.dumps(list(on_ray)) == pickle.dumps(list(local))
    assert on_ray.report.counts == local.report.counts and on_ray.report.quality == local.report.quality
    assert on_ray.report.timings["chunks_computed"] == -(-len(dets) // 6)
    # Run again on the same work folder: everything is resumed, nothing recomputed.
    again = refine(dets, ds, workers=2, backend="ray", chunk_size=6, progress=False, work_dir=tmp_path / "work")
    assert again.report.timings["chunks_resumed"] == -(-len(dets) // 6)
    assert again.report.timings["chunks_computed"] == 0
    assert pickle.dumps(list(again)) == pickle.dumps(list(local))


def test_errors_from_ray_workers_are_clean(cluster, world, tmp_path):
    import shutil

    from rote.data import KittiDataset
    from rote.refine import refine

    ds, dets = world
    root = tmp_path / "copy"
    shutil.copytree(ds.root, root)
    victim = sorted((root / "ppscore").glob("*.npy"))[5]
    tau = np.load(victim)
    tau[0] = np.nan
    np.save(victim, tau)
    with pytest.raises(ValueError, match="non-finite PP-score"):
        refine(dets, KittiDataset(root), workers=2, backend="ray", chunk_size=6, progress=False)


SCRIPT = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from rote.batch import Task, atomic_save_npy, run_batch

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
    env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
    proc = subprocess.Popen([sys.executable, str(script), str(out), cluster], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while len(list(out.glob("*.npy"))) < 4:
        assert proc.poll() is None, proc.stderr.read()
        assert time.time() < deadline, "the job made no progress"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(1.0)  # let actors of the dead driver finish or die
    done_before = sorted(p.name for p in out.glob("*.npy"))
    assert 4 <= len(done_before) < 24
    r = subprocess.run([sys.executable, str(script), str(out), cluster], env=env, capture_output=True, text=True,
                       timeout=180)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    finished = {f"t{int(n[:3])}" for n in done_before}
    assert set(res["skipped"]) >= finished  # nothing finished is redone
    assert len(res["ran"]) + len(res["skipped"]) == 24 and len(res["ran"]) <= 24 - len(done_before)
    for i in range(24):
        np.testing.assert_array_equal(np.load(out / f"{i:03d}.npy"), np.full(1000, i))


def test_ppscore_reference_mode_on_ray_matches_the_process_pool(cluster, world, tmp_path):
    import shutil

    from rote.jobs.ppscore import run_ppscore_job

    ds, _ = world
    copies = {}
    for name, backend, options in (("pool", "process", None), ("ray", "ray", {"address": cluster})):
        root = tmp_path / name
        shutil.copytree(ds.root, root, ignore=shutil.ignore_patterns("ppscore*"))
        run_ppscore_job(root, mode="reference", workers=2, progress=False, report=False, backend=backend,
                        backend_options=options)
        copies[name] = {p.name: np.load(p) for p in sorted((root / "ppscore").glob("*.npy"))}
    assert copies["pool"] and copies["pool"].keys() == copies["ray"].keys()
    for key in copies["pool"]:
        assert np.array_equal(copies["pool"][key], copies["ray"][key]), key


def test_ppscore_map_mode_refuses_a_backend(world):
    from rote.jobs.ppscore import run_ppscore_job

    ds, _ = world
    with pytest.raises(ValueError, match="map mode runs in this process"):
        run_ppscore_job(ds.root, mode="map", backend="ray", progress=False)
