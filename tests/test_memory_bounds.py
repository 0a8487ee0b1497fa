"""Memory that does not grow with the dataset (benchmarks/bench_memory.py):
the PP-score job's map mode scored tile by tile gives the same bytes as one
map of everything, and its report samples points scan by scan as if it had
joined every scan's scores first."""

import numpy as np
import pytest
from _import_layouts import linked_copy

from rote.data import KittiDataset
from rote.method import ppscore_job as job


@pytest.fixture(scope="module")
def world(lyft_world, tmp_path_factory):
    """The shared lyft-like world (tests/conftest.py) linked into a folder of
    this module's, where the tests write their PP-score folders."""
    return linked_copy(lyft_world, tmp_path_factory.mktemp("mem") / "world")


def test_map_mode_in_tiles_gives_the_bytes_of_one_map(world, monkeypatch):
    whole = job.run_ppscore_job(world, mode="map", output="whole", progress=False, report=False)
    assert whole.timings["tiles"] == 1
    monkeypatch.setattr(job, "MAP_POINTS", 0)  # every dataset is "large"
    monkeypatch.setattr(job, "MAP_TILE", 15.0)
    tiled = job.run_ppscore_job(world, mode="map", output="tiled", progress=False, report=False)
    assert tiled.timings["tiles"] > 3
    assert tiled.scored == whole.scored and sorted(tiled.computed) == sorted(whole.computed)
    for fid in whole.scored:
        assert (world / "tiled" / f"{fid}.npy").read_bytes() == (world / "whole" / f"{fid}.npy").read_bytes(), fid


def test_map_mode_batches_of_scans_give_the_bytes_of_one_scan_a_call(world, monkeypatch):
    """Consecutive scans counted in one call (MAP_BATCH) against one call per
    scan, tile by tile too, and resumed after scans deleted inside a batch."""
    monkeypatch.setattr(job, "MAP_BATCH", 1)
    single = job.run_ppscore_job(world, mode="map", output="single", progress=False, report=False)
    monkeypatch.setattr(job, "MAP_BATCH", 5)
    for name, tile_points in (("batched", None), ("batched_tiles", 0)):
        if tile_points is not None:
            monkeypatch.setattr(job, "MAP_POINTS", tile_points)
            monkeypatch.setattr(job, "MAP_TILE", 15.0)
        batched = job.run_ppscore_job(world, mode="map", output=name, progress=False, report=False)
        assert sorted(batched.computed) == sorted(single.computed)
        for fid in single.scored:
            assert (world / name / f"{fid}.npy").read_bytes() == (world / "single" / f"{fid}.npy").read_bytes(), fid
    gone = single.scored[3:9] + single.scored[-2:]
    for fid in gone:
        (world / "batched" / f"{fid}.npy").unlink()
    again = job.run_ppscore_job(world, mode="map", output="batched", progress=False, report=False)
    assert sorted(again.computed) == sorted(gone)
    for fid in gone:
        assert (world / "batched" / f"{fid}.npy").read_bytes() == (world / "single" / f"{fid}.npy").read_bytes(), fid


def test_scan_batches_keep_to_one_traversal_in_driving_order():
    from rote.utils.parallel import Task

    plans = [job.ScanPlan(f"{t}{i:02d}", t, [], {}) for t in (0, 1) for i in range(11)]
    tasks = [Task(p.frame_id, (p,), [f"{p.frame_id}.npy"]) for p in plans]
    batches = job._scan_batches(tasks)
    assert [len(b.args[0]) for b in batches] == [8, 3, 8, 3]
    assert [p.frame_id for b in batches for p in b.args[0]] == [p.frame_id for p in plans]
    assert all(len({p.traversal for p in b.args[0]}) == 1 for b in batches)
    assert batches[1].key == "008" and batches[1].outputs == ["008.npy", "009.npy", "010.npy"]


def test_the_report_samples_as_if_all_scores_were_joined(world):
    job.run_ppscore_job(world, mode="map", output="whole", progress=False, report=False)
    ds = KittiDataset(world)
    frames = [f for f in ds.frame_ids if ds.path("whole", f).is_file()]
    tau = np.concatenate([ds.ppscore(f, "whole") for f in frames])
    cls = np.concatenate([ds.point_labels(f)[0] for f in frames])
    sample = len(tau) // 3
    keep = np.sort(np.random.default_rng(5).choice(len(tau), sample, replace=False))
    rep = job.score_report(ds, frames, output="whole", max_points=sample, seed=5)
    assert rep["sampled"] and rep["points"] == sample and rep["total_points"] == len(tau)
    background = (cls[keep] > 0) & (cls[keep] < 10)
    assert rep["background_points"] == int(background.sum())
    assert rep["background_mean_tau"] == pytest.approx(float(tau[keep][background].mean()), rel=1e-12)
    full = job.score_report(ds, frames, output="whole")
    assert not full["sampled"] and full["points"] == len(tau)


def test_a_loaded_pickle_leaves_no_cycle_behind():
    """The restricted unpickler's memo held its own methods: a cycle that kept
    everything the pickle built on the way (about 40% more than the data, for
    a detections file) alive until a full garbage collection."""
    import gc
    import pickle

    from rote.utils.safe_pickle import loads

    data = pickle.dumps(
        [
            {
                "frame_id": f"{i:06d}",
                "name": np.array(["Car"] * 5),
                "score": np.ones(5, np.float32),
                "boxes_lidar": np.ones((5, 7), np.float32),
            }
            for i in range(30)
        ]
    )
    gc.disable()
    try:
        gc.collect()
        loaded = loads(data)
        assert gc.collect() == 0  # nothing unreachable waits for the collector
    finally:
        gc.enable()
    assert len(loaded) == 30
