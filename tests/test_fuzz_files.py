"""Broken files: seeded mutations of valid files of every kind rote reads
(tests/_fuzz_kinds.py) -- truncated, bytes flipped, lines dropped or
duplicated, values NaN or of the wrong dtype or shape. rote's readers must
answer each with a documented error naming the file (a ValueError or
FileNotFoundError) or with the file's true content; never another
exception, a hang, or a silently wrong value (tests/_fuzz.py says how each
outcome is judged).

Each kind's mutations run in turn: ``SHORT_ROUNDS`` times each in the
default profile, ``LONG_ROUNDS`` times with ``ROTE_FUZZ=long`` (its figures
are in docs/reliability.md, "Broken files"); slow kinds run a share of that
(their ``cost``). ``ROTE_FUZZ_SEED`` changes the seed: a failure names the
seed and the mutation's index, which reproduce it.
"""

import os

import pytest
from _fuzz import FAILURES, fuzz, mutators_of
from _fuzz_kinds import KINDS

SHORT_ROUNDS, LONG_ROUNDS = 2, 100
ROUNDS = LONG_ROUNDS if os.environ.get("ROTE_FUZZ", "short") == "long" else SHORT_ROUNDS
SEED = int(os.environ.get("ROTE_FUZZ_SEED", "0"))


@pytest.mark.parametrize("kind", KINDS, ids=[k.name for k in KINDS])
def test_broken_files_get_a_documented_error_or_their_true_content(kind, tmp_path):
    count = max(1, ROUNDS // kind.cost) * len(mutators_of(kind))
    counts, failures = fuzz(kind, tmp_path, count, seed=SEED)
    print(f"\n{kind.name}: {count} mutated files, " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    assert sum(counts.values()) == count
    assert counts["refused"] > 0 and counts["accepted"] > 0  # both outcomes occur: the judge is not one-sided
    shown = "\n".join(
        f"  seed {SEED} mutation {i} ({name}): {outcome}: {detail}" for i, name, outcome, detail in failures[:10]
    )
    assert not failures, f"{len(failures)} of {count} mutated files: {dict((o, counts[o]) for o in FAILURES)}\n{shown}"


# --------------------------------------------------------------------------- the holes the fuzz test found


import io
import pickle

import numpy as np
import torch
from _fuzz_kinds import FID, N_POINTS, _checkpoint_setup, make_dataset, make_detections


def _refused(path, read, match=None):
    with pytest.raises((ValueError, FileNotFoundError), match=match) as exc:
        read()
    assert str(path) in str(exc.value), exc.value
    return str(exc.value)


@pytest.fixture
def dataset(tmp_path):
    from rote.data import KittiDataset

    root = make_dataset(tmp_path)
    return KittiDataset(root)


def test_scan_files_that_are_not_whole_records_or_hold_nan(dataset):
    vel, labels = dataset.path("velodyne", FID), dataset.path("point_labels", FID)
    good = vel.read_bytes()
    vel.write_bytes(good + b"\0")  # 641 bytes: 160 whole floats, so numpy alone reads 40 points
    _refused(vel, lambda: dataset.points(FID), "multiple of 16")
    pts = np.frombuffer(good, "<f4").reshape(-1, 4).copy()
    for bad in (np.nan, np.inf, 1e6):
        pts2 = pts.copy()
        pts2[5, 1] = bad
        vel.write_bytes(pts2.tobytes())
        _refused(vel, lambda: dataset.points(FID), "NaN or inf|from the sensor")
    vel.write_bytes(pts.astype("<f8").tobytes())  # float64 values: 80 garbage points to a float32 reader
    _refused(vel, lambda: dataset[FID])
    vel.write_bytes(good[:-16])  # one point short: no longer one label per point
    msg = _refused(labels, lambda: dataset.point_labels(FID), "39 points")
    assert str(vel) in msg
    vel.write_bytes(good)
    raw = labels.read_bytes()
    labels.write_bytes(raw[:-2])
    _refused(labels, lambda: dataset.point_labels(FID), "multiple of 4")
    codes = np.frombuffer(raw, "<u4").copy()
    codes[3] = 99  # a class id rote does not have
    labels.write_bytes(codes.tobytes())
    _refused(labels, lambda: dataset.point_labels(FID), "class id 99")


def test_text_files_with_nan_bad_bytes_or_impossible_values(dataset):
    calib, label, pose = (dataset.path(k, FID) for k in ("calib", "label_2", "poses"))
    text = calib.read_text()
    for broken, match in (
        (text.replace("R0_rect: 9", "R0_rect: 7", 1), "not a rotation"),
        (text + text.splitlines()[2] + "\n", "P2 is given twice"),
        (text.replace("P3: ", "P3: nan "), "NaN or inf"),
        (text.replace("P2:", "P2\xff:"), None),
    ):
        calib.write_bytes(broken.encode("latin-1") if "\xff" in broken else broken.encode())
        _refused(calib, lambda: dataset.calib(FID), match)
    calib.write_text(text)
    lines = label.read_text().splitlines()
    car = lines[0].split()
    for field, value, match in (
        (2, "1.5", "occluded"),
        (2, "7", "occluded"),
        (8, "-1.50", "negative box size"),
        (12, "nan", "NaN or inf"),
        (11, "inf", "NaN or inf"),
    ):
        label.write_text("\n".join([" ".join(car[:field] + [value] + car[field + 1 :])] + lines[1:]) + "\n")
        _refused(label, lambda: dataset.labels(FID), match)
        from rote.eval.annotations import read_annos

        _refused(label, lambda: read_annos(label.parent), match)
    label.write_bytes(b"Car \xff" + label.read_bytes())
    _refused(label, lambda: dataset.labels(FID), "UTF-8")
    good = np.loadtxt(pose)
    for edit, match in (
        (lambda p: p.__setitem__((0, 0), 2.0), "not a rotation"),
        (lambda p: p.__setitem__((3, 3), 5.0), "last row"),
        (lambda p: p.__setitem__((2, 2), -1.0), "reflection"),
    ):
        bad = good.copy()
        edit(bad)
        np.savetxt(pose, bad)
        _refused(pose, lambda: dataset.pose(FID), match)


def test_ppscore_files_checked_against_their_scan(dataset):
    path = dataset.path("ppscore", FID)
    tau = np.load(path)
    for bad, match in (
        (tau[:-1], "39 PP-scores for a scan of 40"),
        (np.where(np.arange(N_POINTS) == 2, np.nan, tau), "non-finite"),
        (tau * 3, "outside"),
        ((tau * 100).astype(np.int32), "float"),
        (tau.reshape(2, -1), "1-D"),
    ):
        np.save(path, bad)
        _refused(path, lambda: dataset.ppscore(FID), match)
    path.write_bytes(path.read_bytes()[:60])
    _refused(path, lambda: dataset.ppscore(FID), "not a readable .npy")


def test_traversals_and_splits_of_the_wrong_types(dataset):
    import json

    from rote.data import read_traversals

    path = dataset.root / "traversals.json"
    doc = json.loads(path.read_text())
    for edit, match in (
        (lambda d: d["traversals"][0].update(frames="000000"), "list of frame ids"),
        (lambda d: d["traversals"][0].update(frames=[0, 1]), "list of frame ids"),
        (lambda d: d["traversals"][0]["positions"][0].__setitem__(0, "1.5"), r"\[x, y, z\]"),
        (lambda d: d["traversals"][0]["positions"][0].__setitem__(0, float("nan")), "non-finite"),
        (lambda d: d["traversals"][1]["frames"].__setitem__(0, FID), "appears twice"),
    ):
        bad = json.loads(json.dumps(doc))
        edit(bad)
        path.write_text(json.dumps(bad))
        _refused(path, lambda: read_traversals(path), match)
    split = dataset.root / "ImageSets" / "train.txt"
    from rote.data import KittiDataset

    split.write_text("000000\n000001\n000000\n")
    _refused(split, lambda: KittiDataset(dataset.root, "train"), "listed twice")
    split.write_text("\n")
    _refused(split, lambda: KittiDataset(dataset.root, "train"), "no scans")


def test_detection_files_with_damaged_strings_counts_or_frame_ids(tmp_path):
    from rote.data.detections import load_detections, save_detections
    from rote.eval.annotations import read_annos

    dets = make_detections()
    path = tmp_path / "result.pkl"
    dets[2]["frame_id"] = -3
    path.write_bytes(pickle.dumps(dets))
    _refused(path, lambda: load_detections(path), "non-negative")
    dets = make_detections()
    data = bytearray(pickle.dumps(dets))
    at = data.index("Pedestrian".encode("utf-32-le"))  # a name's UCS-4 code point made impossible
    data[at + 3] = 0x7F
    path.write_bytes(bytes(data))
    for read in (load_detections, read_annos):
        _refused(path, lambda: read(path), "no character")
    dets[0]["boxes_lidar"] = dets[0]["boxes_lidar"].astype(complex)
    path.write_bytes(pickle.dumps(dets))
    _refused(path, lambda: read_annos(path), "real numbers")
    dets[0]["boxes_lidar"] = make_detections()[0]["boxes_lidar"]
    dets[2]["score"][1] = np.nan
    path.write_bytes(pickle.dumps(dets))
    _refused(path, lambda: read_annos(path), "non-finite")  # at read time, naming the file
    npz = tmp_path / "result.npz"
    save_detections([{k: v for k, v in d.items() if k != "metadata"} for d in make_detections()], npz)
    arrays = dict(np.load(npz))
    for key, value, match in (
        ("__counts__", arrays["__counts__"] + 0.5, "whole counts"),
        ("__counts__", None, "whole"),
        ("box/score", np.asarray(1.0), "no rows"),
        ("scan/frame_id", np.asarray("x"), "no rows"),
    ):
        bad = dict(arrays)
        if value is None:
            del bad[key]
        else:
            bad[key] = value
        buf = io.BytesIO()
        np.savez(buf, **bad)
        npz.write_bytes(buf.getvalue())
        _refused(npz, lambda: load_detections(npz), match)


def test_configs_with_nan_or_fractional_counts(tmp_path):
    from rote.models import load_config
    from rote.models.config import CONFIG_DIR

    small, paper = [(CONFIG_DIR / f"pointrcnn_{name}.yaml").read_text() for name in ("small", "paper")]
    path = tmp_path / "c.yaml"
    for old, new, match in (
        ("lr: 0.0015", "lr: .nan", "finite"),
        ("num_points: 4096", "num_points: 4096.5", "whole"),
        ("radii: [0.5, 1.0]", "radii: [0.5, .inf]", "finite"),
        ("nsamples: [16, 16]", "nsamples: [16, 1.5]", "whole"),
        ("mlps: [[16, 32], [16, 32]]", "mlps: [16, 32]", "list like"),
        ("lr: 0.0015", "lr: 2024-13-01", "not valid YAML"),
        ("Cyclist: 15}", "Cyclist: .inf}", "per_class.Cyclist must be a finite"),
        ("num_points: 4096", "num_points: 1000000000000", r"below 2\*\*31"),
    ):
        text = small if old in small else paper  # small names paper as its base and has the keys it changes
        assert old in text, old
        path.write_text(text.replace(old, new, 1))
        _refused(path, lambda: load_config(path), match)
    path.write_bytes(small.encode() + b"\xff")
    _refused(path, lambda: load_config(path), "UTF-8")


def test_checkpoints_with_damaged_or_unfitting_weights(tmp_path):
    from rote.models import load_model

    ctx = _checkpoint_setup(tmp_path)
    path = ctx["path"]
    good = path.read_bytes()
    weight = max(ctx["state"].values(), key=lambda t: t.numel()).numpy().tobytes()
    at = good.index(weight[:64])  # a bit flipped in the weights: torch.load alone reads it without a word
    bad = bytearray(good)
    bad[at + 10] ^= 0x10
    path.write_bytes(bytes(bad))
    _refused(path, lambda: load_model(path), "damaged archive")
    ckpt = torch.load(io.BytesIO(good), weights_only=True)
    for edit, match in (
        (lambda c: c["model"]["point_head.cls_layers.out.bias"].fill_(float("nan")), "NaN"),
        (lambda c: c["model"].pop("point_head.cls_layers.out.bias"), "no weight"),
        (lambda c: c["model"].update({"point_head.cls_layers.out.bias": torch.zeros(7)}), "needs"),
        (lambda c: c.pop("config"), "'config' dict"),
        (lambda c: c["config"]["data"].update(num_points=0.5), "whole number"),
        (lambda c: c["config"]["model"]["point_head"].update(cls_fc=[10**30]), r"below 2\*\*31"),
    ):
        c = torch.load(io.BytesIO(good), weights_only=True)
        edit(c)
        torch.save(c, path)
        _refused(path, lambda: load_model(path), match)
    path.write_bytes(good)
    model = load_model(path)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in ckpt["model"].items())


def test_a_broken_scan_inside_a_job_is_a_one_line_error(tmp_path):
    """A broken file met inside a batch task (here the PP-score job's window
    mode) is the command's usual one-line error, exit 2."""
    import dataclasses
    import subprocess
    import sys

    from rote.sim import get_preset, simulate

    p = get_preset("lyft-like")
    preset = get_preset(p, route_length=25.0, traversals=3, lidar=dataclasses.replace(p.lidar, azimuth_steps=100))
    root = tmp_path / "world"
    simulate(root, preset, seed=3, workers=1, progress=False)
    scan = sorted((root / "velodyne").glob("*.bin"))[1]
    scan.write_bytes(scan.read_bytes() + b"\0")
    run = subprocess.run(
        [sys.executable, "-m", "rote", "ppscore", str(root), "--mode", "window", "--workers", "1", "--no-progress"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2, run.stderr
    assert run.stderr.startswith("rote ppscore: error: ") and str(scan) in run.stderr and "Traceback" not in run.stderr
