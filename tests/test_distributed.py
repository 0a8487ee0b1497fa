"""Data-parallel training and prediction under torchrun: two gloo processes
on loopback against one process.

* Two processes with a batch of 2 each end with the parameters of one
  process with a batch of 4 (the toy detector of _distributed_worker.py,
  whose loss is a mean of per-scan losses: see there why PointRCNN's is not).
* A two-process run killed in its second epoch resumes from rank 0's last
  checkpoint and ends where the run that was not killed ended.
* PointRCNN trains under torchrun (rank 0 the one writer; the run folder
  records the world size), and its prediction split across two ranks is
  one rank's prediction.
* With ROTE_SLOW=1: `rote adapt` under torchrun predicts as one process
  does and rank 0 alone writes the rounds.
"""

import json
import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from _distributed_worker import ToyNet, toy_config, train_toy
from test_models import tiny_config

from rote.apps.cli import main
from rote.data.detections import load_detections
from rote.training import distributed
from rote.training.distributed import World, world_from_env
from rote.training.trainer import seed_everything

HERE = Path(__file__).parent
TIMEOUT_S = 600


def torchrun(*args, cwd=HERE):
    """`args` under ``torchrun --standalone --nproc_per_node 2`` (a free port on loopback)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", *map(str, args)]
    return subprocess.run(
        cmd, cwd=cwd, capture_output=True, text=True, timeout=TIMEOUT_S, env={**os.environ, "OMP_NUM_THREADS": "1"}
    )


def ok(proc):
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@contextmanager
def one_thread():
    """This process on one thread, as each torchrun process (OMP_NUM_THREADS=1):
    the same kernels' rounding, and no oversubscription of the cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def weights(run) -> dict:
    return torch.load(Path(run) / "model.pt", weights_only=True)["model"]


def log_of(run) -> list:
    return [json.loads(line) for line in (Path(run) / "log.jsonl").read_text().splitlines()]


def test_the_launch_is_read_from_torchrun_variables_and_bad_ones_are_named():
    assert world_from_env({}) == World() and not World().distributed
    assert world_from_env({"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1"}) == World(3, 4, 1)
    for env, problem in (
        ({"WORLD_SIZE": "2"}, "RANK is not"),
        ({"RANK": "2", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}, "RANK=2 is outside 0..1"),
        ({"RANK": "x", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}, "RANK='x' is not an integer"),
    ):
        with pytest.raises(ValueError, match=problem):
            world_from_env(env)


def test_scans_are_shared_in_whole_batches_that_join_in_order():
    for n, batch, ranks in ((8, 3, 2), (10, 4, 3), (2, 4, 3), (0, 2, 2)):
        shares = [distributed.batch_share(n, batch, World(r, ranks, r)) for r in range(ranks)]
        assert [i for s in shares for i in s] == list(range(n))
        assert all(s.start % batch == 0 for s in shares if len(s))


@pytest.fixture(scope="module")
def world(kitti_world):
    return kitti_world  # read-only, shared (tests/conftest.py)


@pytest.fixture(scope="module")
def toy_runs(world, tmp_path_factory):
    base = tmp_path_factory.mktemp("toy")
    runs = {"one_b4": base / "one_b4", "one_b2": base / "one_b2", "two_b2": base / "two_b2"}
    with one_thread():
        train_toy(world, runs["one_b4"], 4)
        train_toy(world, runs["one_b2"], 2)
    ok(torchrun("_distributed_worker.py", world, runs["two_b2"], 2))
    return runs


def test_two_processes_end_where_one_process_with_their_global_batch_ends(toy_runs):
    one, two, other = weights(toy_runs["one_b4"]), weights(toy_runs["two_b2"]), weights(toy_runs["one_b2"])
    seed_everything(toy_config(4)["train"]["seed"])
    init = ToyNet(toy_config(4)).state_dict()  # the trainer's initial weights
    assert max((one[k] - init[k]).abs().max() for k in one) > 1e-3  # training moved them
    assert all(torch.allclose(one[k], two[k], rtol=1e-5, atol=1e-6) for k in one)
    # One process with the per-process batch (another schedule, other steps) ends elsewhere.
    assert max((one[k] - other[k]).abs().max() for k in one) > 1e-4
    # The run folder says how it was trained; the log has one writer.
    section = yaml.safe_load((toy_runs["two_b2"] / "config.yaml").read_text())["distributed"]
    assert section == {"world_size": 2, "batch_per_process": 2, "global_batch": 4, "sync_bn": False}
    assert "distributed" not in yaml.safe_load((toy_runs["one_b4"] / "config.yaml").read_text())
    for run, world_size in ((toy_runs["two_b2"], 2), (toy_runs["one_b4"], 1)):
        log = log_of(run)
        assert [r["world_size"] for r in log if r["event"] == "start"] == [world_size]
        assert [(r["epoch"], r["iter"]) for r in log if r["event"] == "iter"] == [(1, 0), (1, 1), (2, 0), (2, 1)]
    # The per-step losses the two-process run logs are its ranks' mean: one process's losses.
    l1 = [r["loss"] for r in log_of(toy_runs["one_b4"]) if r["event"] == "iter"]
    l2 = [r["loss"] for r in log_of(toy_runs["two_b2"]) if r["event"] == "iter"]
    assert np.allclose(l1, l2, rtol=1e-5)


def test_a_killed_two_process_run_resumes_and_ends_where_the_whole_run_ends(world, toy_runs, tmp_path):
    run = tmp_path / "killed"
    killed = torchrun("_distributed_worker.py", world, run, 2, 4)  # rank 1 dies at step 2 of epoch 2
    assert killed.returncode != 0
    assert (run / "checkpoints" / "epoch_001.pt").is_file()
    assert not (run / "checkpoints" / "epoch_002.pt").exists() and not (run / "model.pt").exists()
    ok(torchrun("_distributed_worker.py", world, run, 2))
    assert [r["epoch"] for r in log_of(run) if r["event"] == "start"] == [0, 1]
    assert [(r["epoch"], r["iter"]) for r in log_of(run) if r["event"] == "iter"] == [(1, 0), (1, 1), (2, 0), (2, 1)]
    whole, resumed = weights(toy_runs["two_b2"]), weights(run)
    assert all(torch.allclose(whole[k], resumed[k], rtol=1e-6, atol=1e-7) for k in whole)
    # A run of two processes is resumed by two: one process is refused, naming both.
    with pytest.raises(ValueError, match="trained by 2 processes .global batch 4., not 1 process"):
        train_toy(world, run, 2)


def test_pointrcnn_trains_and_predicts_split_across_two_ranks(world, tmp_path, capsys):
    cfg = tiny_config()
    cfg["train"].update(epochs=1, batch_size=1, log_every=1)
    cfg["data"]["augment"]["gt_sampling"]["per_class"] = {"Car": 6}
    cfg["model"]["post"]["score_thresh"] = 0.0  # a model of two steps: keep its boxes so that there are some
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    run = tmp_path / "run"
    ok(
        torchrun(
            "-m",
            "rote",
            "train",
            "--config",
            path,
            "--dataset",
            world,
            "--out",
            run,
            "--max-scans",
            4,
            "--no-progress",
            "--device",
            "cpu",
        )
    )
    assert [r["global_batch"] for r in log_of(run) if r["event"] == "start"] == [2]
    assert len([r for r in log_of(run) if r["event"] == "iter"]) == 2  # 4 scans, 2 per step: rank 0 logs
    # Split in whole batches of 3 (8 val scans: 3 on rank 0, 5 on rank 1), joined in scan order.
    two = tmp_path / "two.pkl"
    ok(
        torchrun(
            "-m",
            "rote",
            "predict",
            "--ckpt",
            run / "model.pt",
            "--dataset",
            world,
            "--out",
            two,
            "--batch-size",
            3,
            "--no-progress",
            "--device",
            "cpu",
        )
    )
    one = tmp_path / "one.pkl"
    with one_thread():
        assert (
            main(
                [
                    "predict",
                    "--ckpt",
                    str(run / "model.pt"),
                    "--dataset",
                    str(world),
                    "--out",
                    str(one),
                    "--batch-size",
                    "3",
                    "--no-progress",
                    "--device",
                    "cpu",
                ]
            )
            == 0
        )
    a, b = load_detections(one), load_detections(two)
    assert [d["frame_id"] for d in a] == [d["frame_id"] for d in b] and len(a) == 8
    assert sum(len(d["name"]) for d in a) > 0
    for da, db in zip(a, b):
        assert set(da) == set(db) and all(np.array_equal(da[k], db[k]) for k in da)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".two")) == []  # parts removed


@pytest.mark.skipif(os.environ.get("ROTE_SLOW") != "1", reason="slow: set ROTE_SLOW=1 to run")
def test_adapt_under_torchrun_predicts_as_one_process_and_has_one_writer(world, tmp_path):
    from rote.models import PointRCNN

    cfg = tiny_config()
    cfg["train"].update(batch_size=1)
    cfg["model"]["post"]["score_thresh"] = 0.0  # an untrained model: keep its boxes so that there are pseudo-labels
    torch.manual_seed(0)
    source = tmp_path / "source.pt"
    torch.save(PointRCNN(cfg).checkpoint(), source)
    args = [
        "adapt",
        "--source-ckpt",
        source,
        "--target",
        world,
        "--method",
        "vanilla",
        "--score-threshold",
        0,
        "--rounds",
        1,
        "--max-scans",
        4,
        "--no-progress",
        "--device",
        "cpu",
    ]
    ok(torchrun("-m", "rote", *args, "--out", tmp_path / "two"))
    with one_thread():
        assert main([str(a) for a in args] + ["--out", str(tmp_path / "one")]) == 0
    for name in ("round_00/val_result.pkl", "round_01/detections.pkl", "round_01/pseudo.pkl"):
        a, b = load_detections(tmp_path / "one" / name), load_detections(tmp_path / "two" / name)
        assert [d["frame_id"] for d in a] == [d["frame_id"] for d in b], name
        assert all(np.array_equal(da[k], db[k]) for da, db in zip(a, b) for k in da), name
    assert [r["round"] for r in log_of(tmp_path / "two")] == [0, 1]  # rank 0 wrote the rounds' records
    section = yaml.safe_load((tmp_path / "two" / "round_01" / "train" / "config.yaml").read_text())["distributed"]
    assert section["world_size"] == 2 and section["global_batch"] == 2
