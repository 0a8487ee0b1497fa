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
