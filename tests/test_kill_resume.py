"""Kill and resume: every resumable job, SIGKILLed at seeded random moments
and started again with the same command, ends with the bytes of an
uninterrupted run, and no kill leaves a partial file under a finished
name (the harness: tests/_kill_resume.py). Two runs on one folder at once:
the second is refused (rote.utils.lockfile), and a stale lock is taken over.

Default: one kill per job at the cheapest settings. ``ROTE_KILL_TESTS=long``:
several kills per job, larger settings (worker pools, the whole tiny demo)
and a concurrent second run of every job. ``ROTE_KILL_SEED`` changes the
kill moments; ``ROTE_KILL_REPORT=FILE`` appends each job's figures to FILE.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml
from _import_layouts import linked_copy, write_kitti_odometry, write_lyft_kitti
from _kill_resume import (
    Figures,
    Job,
    Volatile,
    cpu_seconds,
    json_without,
    jsonl_without,
    lines_without,
    record,
    reference,
    trials,
)
from test_models import tiny_config

from rote.apps.cli import main
from rote.apps.demo import run_demo
from rote.utils.lockfile import LOCK_NAME, FolderInUse, folder_lock, read_lock

LONG = os.environ.get("ROTE_KILL_TESTS") == "long"
KILLS = 5 if LONG else 1
SEED = int(os.environ.get("ROTE_KILL_SEED", "0"))


# --------------------------------------------------------------------------- inputs


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return tmp_path_factory.mktemp("kill")


@pytest.fixture(scope="module")
def world(lyft_world):
    return lyft_world  # lyft-like, 3 traversals of 120 m, shared with the import tests (tests/conftest.py)


@pytest.fixture(scope="module")
def scored(lyft_scored, base):
    """The world with map-mode PP-scores (shared: tests/conftest.py) and a 4-scan val split (for adapt)."""
    root = base / "scored"
    linked_copy(lyft_scored, root, ppscores=True)
    (root / "ImageSets").unlink()
    (root / "ImageSets").mkdir()
    for f in (lyft_scored / "ImageSets").iterdir():
        (root / "ImageSets" / f.name).write_bytes(f.read_bytes())
    val = (lyft_scored / "ImageSets" / "val.txt").read_text().split()
    (root / "ImageSets" / "val4.txt").write_text("".join(f"{v}\n" for v in val[:4]))
    return root


@pytest.fixture(scope="module")
def tiny_yaml(base):
    cfg = tiny_config()
    cfg["train"].update(epochs=2, batch_size=2, log_every=1)
    cfg["data"]["augment"]["gt_sampling"]["per_class"] = {"Car": 6}
    cfg["model"]["post"]["score_thresh"] = 0.0  # an untrained model: keep its boxes so that adapt has some
    path = base / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


# --------------------------------------------------------------------------- the jobs


def rote(*args) -> list:
    return ["-m", "rote", *map(str, args)]


TRAIN_LOG = Volatile(
    "log.jsonl",
    "a start record per launch (a resume adds its own, with its wall-clock time); each epoch's wall time and speed",
    jsonl_without("seconds", "scans_per_s", events=("start",)),
)


def simulate_job(base):
    out = base / "simulate"
    size = (
        ["--route-length", 40, "--traversals", 3, "--workers", 2]
        if LONG
        else ["--route-length", 20, "--traversals", 2, "--workers", 1]
    )
    return Job(
        "simulate",
        rote("simulate", "--preset", "lyft-like", *size, "--out", out, "--no-progress"),
        out,
        out / LOCK_NAME,
    )


def ppscore_job(base, dataset, mode):
    out = dataset / f"ppscore_{mode}"
    if mode == "window":
        opts = ["--workers", 2] if LONG else ["--split", "val", "--workers", 1]
    else:
        opts = ["--workers", 2 if LONG else 1]
    return Job(
        f"ppscore-{mode}",
        rote("ppscore", dataset, "--mode", mode, "--output", out.name, *opts, "--no-progress"),
        out,
        out / LOCK_NAME,
    )


def refine_job(base, scored, detections):
    out = base / "refine"
    pseudo = out / "pseudo.pkl"
    return Job(
        "refine",
        rote(
            "refine",
            "--detections",
            detections,
            "--dataset",
            scored,
            "--out",
            pseudo,
            "--report-json",
            out / "report.json",
            "--chunk-size",
            8,
            "--workers",
            2 if LONG else 1,
            "--no-progress",
        ),
        out,
        out / f".{pseudo.name}.work" / LOCK_NAME,
        [
            Volatile(
                "report.json",
                "the report's timings: wall times, and how many chunks the run resumed rather than computed",
                json_without("timings", "seconds"),
            )
        ],
    )


def train_job(base, world, tiny_yaml):
    out = base / "train"
    return Job(
        "train",
        rote(
            "train",
            "--config",
            tiny_yaml,
            "--dataset",
            world,
            "--out",
            out,
            "--max-scans",
            8 if LONG else 2,
            "--no-progress",
        ),
        out,
        out / LOCK_NAME,
        [TRAIN_LOG],
    )


def adapt_job(base, scored, ckpt):
    out = base / "adapt"
    times = json_without("seconds", "time")
    return Job(
        "adapt",
        rote(
            "adapt",
            "--source-ckpt",
            ckpt,
            "--target",
            scored,
            "--out",
            out,
            "--rounds",
            2 if LONG else 1,
            "--max-scans",
            4,
            "--val-split",
            "val4",
            "--no-progress",
        ),
        out,
        out / LOCK_NAME,
        [
            Volatile("round_*/round.json", "the round's wall time and the clock time it ended", times),
            Volatile(
                "log.jsonl", "one record per round, with its wall time and clock time", jsonl_without("seconds", "time")
            ),
            Volatile("round_*/train/log.jsonl", TRAIN_LOG.reason, TRAIN_LOG.mask),
        ],
    )


def import_job(base, world, fmt):
    out = base / f"import-{fmt}"
    src = base / f"src-{fmt}"
    if fmt == "kitti-odometry":
        if not src.exists():
            write_kitti_odometry(world, src)
        extra = []
    else:
        tracks = src / "tracks.json"
        if not src.exists():
            tracks, _, _ = write_lyft_kitti(world, src)
        extra = ["--track-list", tracks]
    return Job(f"import-{fmt}", rote("import", fmt, src, *extra, "--out", out, "--no-progress"), out, out / LOCK_NAME)


# run_demo with the settings of test_demo (no preset of the CLI has them);
# a refusal (the folder in use) ends it as the CLI would: the message, status 2.
DEMO_SCRIPT = textwrap.dedent("""
    import json, sys
    from rote.apps.demo import run_demo
    only = sys.argv[3].split(",") if sys.argv[3] else None
    try:
        run_demo(sys.argv[1], json.loads(open(sys.argv[2]).read()), only=only, progress=False)
    except ValueError as exc:
        print(f"rote demo: error: {exc}", file=sys.stderr)
        sys.exit(2)
""")


def demo_job(base):
    from test_demo import WORLD, tiny_settings

    out = base / "demo"
    settings = base / "demo-settings.json"
    # Short: the target world (a shorter one) and its PP-scores only.
    short = {"target": {"preset": "lyft-like", **WORLD, "traversals": 3, "route_length": 50.0}}
    settings.write_text(json.dumps(tiny_settings() if LONG else tiny_settings(**short)))
    only = "" if LONG else "ppscore"
    stage_times = json_without("wall_s", "cpu_s", "finished", "status")
    return Job(
        "demo",
        ["-c", DEMO_SCRIPT, str(out), str(settings), only],
        out,
        out / LOCK_NAME,
        [
            Volatile("cache/*/stage.json", "the stage's wall and CPU time and the clock time it ended", stage_times),
            Volatile(
                "demo.json",
                "wall times, the command line, and which stages this run computed or "
                "reused (a resumed run reuses those finished before the kill)",
                json_without("wall_s", "cpu_s", "finished", "status", "argv"),
            ),
            Volatile(
                "report.md",
                "the time-per-stage table (computed or reused by this run, wall and CPU "
                "seconds) and the clock time the report was written",
                lines_without(
                    r"^\|[^|]*\|\s*(ran|reused)?\s*\|\s*\d+\s*\|\s*\d+\s*\||"
                    r"^Written \d{4}-\d\d-\d\d"
                ),
            ),
            Volatile(
                "report.json",
                "the stages' records as in demo.json, and each self-training round's wall time and clock time",
                json_without("wall_s", "cpu_s", "finished", "status", "seconds", "time"),
            ),
            Volatile("figures/stage_times.png", "a bar chart of the stages' wall times"),
            Volatile(
                "cache/*/round.json",
                "the self-training round's wall time and the clock time it ended",
                json_without("seconds", "time"),
            ),
            Volatile(
                "cache/*log.jsonl",
                TRAIN_LOG.reason + "; self-training: a record per round with its wall time and clock time",
                jsonl_without("seconds", "scans_per_s", "time", events=("start",)),
            ),
        ],
    )


# --------------------------------------------------------------------------- the kill matrix


def in_process(job: Job):
    """The uninterrupted reference run, in this process (saves a start)."""
    if job.argv[0] == "-m":
        return lambda: _check(main(job.argv[2:]) == 0, job)
    assert job.argv[:2] == ["-c", DEMO_SCRIPT]
    out, settings, only = job.argv[2:]
    return lambda: run_demo(
        out, json.loads(Path(settings).read_text()), only=only.split(",") if only else None, progress=False
    )


def _check(ok, job):
    assert ok, f"{job.name}: the uninterrupted run failed"


def kill_trials(job: Job, ref: dict, figures: Figures, tmp_path, concurrent: bool = False, *, timing) -> None:
    """The kills (the short profile's one lands in the middle half of a run:
    a later one often misses a run that goes faster than the reference)."""
    rng = np.random.default_rng([SEED, zlib.crc32(job.name.encode())])
    trials(
        job,
        ref,
        kills=KILLS,
        rng=rng,
        figures=figures,
        logs=tmp_path / "logs",
        concurrent=concurrent or LONG,
        window=(0.02, 1.0) if LONG else (0.1, 0.5),
    )
    figures.wall_s, figures.cpu_s = time.perf_counter() - timing[0], cpu_seconds() - timing[1]
    record(figures)
    assert figures.kills == KILLS and figures.differences == 0 and figures.partial == 0


def run_matrix(job: Job, tmp_path, concurrent: bool = False) -> Figures:
    t0, c0 = time.perf_counter(), cpu_seconds()
    figures = Figures(job.name)
    ref = reference(job, in_process(job), figures)
    kill_trials(job, ref, figures, tmp_path, concurrent, timing=(t0, c0))
    return figures


@pytest.fixture(scope="module")
def train_reference(base, world, tiny_yaml):
    """The train job's uninterrupted run (its model is adapt's source model)."""
    t0, c0 = time.perf_counter(), cpu_seconds()
    job = train_job(base, world, tiny_yaml)
    figures = Figures(job.name)
    ref = reference(job, in_process(job), figures)
    return job, ref, figures, (t0, c0)


def test_simulate(base, tmp_path):
    # Also a second `rote simulate` into the folder while the first works: refused.
    assert run_matrix(simulate_job(base), tmp_path, concurrent=True).refused == 1


@pytest.mark.parametrize("mode", ["map", "window", "authors"])
def test_ppscore(base, world, mode, tmp_path):
    data = base / "pp-data"
    if not data.exists():
        linked_copy(world, data)
    run_matrix(ppscore_job(base, data, mode), tmp_path)


def test_refine(base, scored, tmp_path):
    from rote.data import KittiDataset
    from rote.data.detections import save_detections
    from rote.sim.noisy_detector import NoisyDetector

    dets = save_detections(NoisyDetector(seed=0).detect_all(KittiDataset(scored)), base / "result.pkl")
    run_matrix(refine_job(base, scored, dets), tmp_path)


def test_train(train_reference, tmp_path):
    job, ref, figures, (t0, c0) = train_reference
    # The reference's time is counted here, not where it ran (for adapt's source model, maybe earlier).
    t1, c1 = time.perf_counter(), cpu_seconds()
    kill_trials(job, ref, figures, tmp_path, timing=(t1 - figures.reference_s, c1 - figures.reference_cpu_s))


def test_adapt(base, scored, train_reference, tmp_path):
    job = train_reference[0]
    ckpt = job.out.with_name(job.out.name + ".reference") / "model.pt"
    run_matrix(adapt_job(base, scored, ckpt), tmp_path)


@pytest.mark.parametrize("fmt", ["lyft-kitti"] + (["kitti-odometry"] if LONG else []))
def test_import(base, world, fmt, tmp_path):
    run_matrix(import_job(base, world, fmt), tmp_path)


def test_demo(base, tmp_path):
    run_matrix(demo_job(base), tmp_path)


# --------------------------------------------------------------------------- the lock

HOLD = textwrap.dedent("""
    import sys, time
    from rote.utils.lockfile import folder_lock
    with folder_lock(sys.argv[1]):
        print("held", flush=True)
        time.sleep(120)
""")


def test_second_live_process_is_refused(tmp_path, capsys):
    folder = tmp_path / "out"
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(
            FolderInUse,
            match=rf"{folder} is in use by another rote run: pid {holder.pid} on host "
            rf"{socket.gethostname()}",
        ):
            with folder_lock(folder):
                pass
        # A job refuses it too, and writes nothing (test_simulate refuses a second `rote simulate`).
        capsys.readouterr()
        assert main(["simulate", "--out", str(folder), "--route-length", "20", "--no-progress"]) == 2
        assert f"{folder} is in use by another rote run: pid {holder.pid}" in capsys.readouterr().err
        assert sorted(p.name for p in folder.iterdir()) == [LOCK_NAME]
    finally:
        holder.kill()
        holder.wait()
    # The holder is dead: its lock is stale and taken over.
    with folder_lock(folder) as path:
        assert read_lock(path)["pid"] == os.getpid()
    assert not (folder / LOCK_NAME).exists()


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_lock_is_taken_over_and_its_temp_files_removed(tmp_path, capsys):
    folder = tmp_path / "out"
    (folder / "sub").mkdir(parents=True)
    pid = _dead_pid()
    (folder / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": socket.gethostname(), "started": None}))
    (folder / "sub" / ".scan.bin.k2j4.tmp").write_bytes(b"half")  # what a killed atomic write leaves
    (folder / "sub" / "scan.bin").write_bytes(b"done")
    with folder_lock(folder) as path:
        assert read_lock(path)["pid"] == os.getpid()
        with folder_lock(folder):  # a nested entry of the same process shares the lock
            pass
        assert path.is_file()
    assert not path.exists() and not (folder / "sub" / ".scan.bin.k2j4.tmp").exists()
    assert (folder / "sub" / "scan.bin").read_bytes() == b"done"
    assert f"took over the lock of pid {pid}" in capsys.readouterr().err


def test_reused_pid_and_other_hosts(tmp_path, monkeypatch):
    folder = tmp_path / "out"
    folder.mkdir()
    # A live pid that started at another time is not the holder: the lock is stale.
    (folder / LOCK_NAME).write_text(json.dumps({"pid": os.getppid(), "host": socket.gethostname(), "started": "-1"}))
    with folder_lock(folder):
        pass
    # A holder on another host cannot be checked: refused, with the file to delete if it is gone.
    (folder / LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "elsewhere.example", "started": None}))
    with pytest.raises(FolderInUse, match=r"pid 1 on host elsewhere\.example.*delete .*\.rote\.lock"):
        with folder_lock(folder):
            pass
    # A live holder: refused, except in the other ranks of a torchrun launch (they work under rank 0's lock).
    from rote.utils.lockfile import _start_time

    parent = {"pid": os.getppid(), "host": socket.gethostname(), "started": _start_time(os.getppid())}
    (folder / LOCK_NAME).write_text(json.dumps(parent))
    with pytest.raises(FolderInUse, match=f"pid {os.getppid()} on host"):
        with folder_lock(folder):
            pass
    with monkeypatch.context() as env:
        env.setenv("WORLD_SIZE", "2")
        env.setenv("RANK", "1")
        with folder_lock(folder):
            assert read_lock(folder / LOCK_NAME) == parent
    # Not a lock of rote's (every lock is written whole): taken over.
    (folder / LOCK_NAME).write_text('{"pid": 12')
    with folder_lock(folder):
        pass
    # A file where the folder should be.
    (folder / "a-file").write_text("")
    with pytest.raises(ValueError, match="not a folder"):
        with folder_lock(folder / "a-file"):
            pass


def test_lock_leaves_no_folder_behind_when_the_job_refuses_its_input(tmp_path):
    out = tmp_path / "new"
    assert main(["simulate", "--out", str(out), "--seed", "-1", "--no-progress"]) == 2
    assert not out.exists()


def test_a_resumed_training_log_keeps_the_finished_epochs_only(tmp_path):
    from rote.training.trainer import keep_log_of_finished_epochs, read_log

    log = tmp_path / "log.jsonl"
    records = [
        {"event": "start", "epoch": 0},
        {"event": "iter", "epoch": 1, "step": 0},
        {"event": "epoch", "epoch": 1},
        {"event": "iter", "epoch": 2, "step": 1},
    ]
    log.write_text("".join(json.dumps(r) + "\n" for r in records) + '{"event": "iter", "ep')  # cut by a kill
    keep_log_of_finished_epochs(log, 1)  # the checkpoint holds epoch 1
    assert read_log(log) == records[:3]
    keep_log_of_finished_epochs(log, 0)  # killed before the first checkpoint
    assert read_log(log) == records[:1]
