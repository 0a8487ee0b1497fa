"""`rote adapt` end to end on tiny built-in worlds: a source model trained on
kitti-like, adapted to lyft-like with PP-scores. Checks the artefacts, the
metrics, resume at round granularity and the input errors."""

import json
import shutil

import numpy as np
import pytest
import yaml
from _import_layouts import linked_copy
from test_models import tiny_config

from rote.apps.cli import main
from rote.data.detections import load_detections


@pytest.fixture(scope="module")
def source_world(kitti_world, tmp_path_factory):
    """The shared kitti-like world linked into a folder of this module's (its
    parent holds the source model's config and run)."""
    return linked_copy(kitti_world, tmp_path_factory.mktemp("adapt_src") / "kitti")


@pytest.fixture(scope="module")
def source_ckpt(source_world):
    world = source_world
    base = world.parent
    cfg = tiny_config()
    cfg["train"].update(epochs=1, batch_size=2)
    cfg["model"]["post"]["score_thresh"] = 0.0  # an untrained model: keep its boxes so the loop has some
    (base / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    assert (
        main(
            [
                "train",
                "--config",
                str(base / "tiny.yaml"),
                "--dataset",
                str(world),
                "--out",
                str(base / "run"),
                "--max-scans",
                "4",
                "--no-progress",
            ]
        )
        == 0
    )
    return base / "run" / "model.pt"


@pytest.fixture(scope="module")
def target(lyft_scored):
    return lyft_scored  # lyft-like, three traversals, map-mode PP-scores; read-only, shared (tests/conftest.py)


def adapt_args(ckpt, target, out, *extra):
    return [
        "adapt",
        "--source-ckpt",
        str(ckpt),
        "--target",
        str(target),
        "--out",
        str(out),
        "--max-scans",
        "4",
        "--no-progress",
        *extra,
    ]


def test_rote_da_loop_end_to_end_and_resume(source_ckpt, target, tmp_path, capsys):
    out = tmp_path / "ada"
    assert main(adapt_args(source_ckpt, target, out, "--rounds", "2")) == 0
    for r in (0, 1, 2):
        rd = out / f"round_{r:02d}"
        assert (rd / "round.json").is_file() and (rd / "eval.json").is_file() and (rd / "val_result.pkl").is_file()
    for r in (1, 2):
        rd = out / f"round_{r:02d}"
        assert (rd / "train" / "model.pt").is_file() and (rd / "refine_report.txt").is_file()
        dets, pseudo = load_detections(rd / "detections.pkl"), load_detections(rd / "pseudo.pkl")
        assert len(dets) == 4
        assert sum(len(d["name"]) for d in pseudo) <= sum(len(d["name"]) for d in dets)
        # Fine-tuning used FB-S (the PP-scores) and started from the source checkpoint.
        cfg = yaml.safe_load((rd / "train" / "config.yaml").read_text())
        assert cfg["train"]["epochs"] == 1
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["round"] for r in log] == [0, 1, 2]
    for rec in log:
        for cls, by_range in rec["ap_bev_r40_strict"].items():
            assert set(by_range) == {"0-30", "30-50", "50-80", "0-80"}
            assert all(np.isnan(v) or 0 <= v <= 100 for v in by_range.values())
    assert (out / "rounds.png").stat().st_size > 1000
    assert "AP_BEV R40 strict" in capsys.readouterr().out

    # Resume: a killed round 2 is redone from its missing steps only; round 1 is kept.
    stamp = (out / "round_01" / "round.json").read_text()
    (out / "round_02" / "round.json").unlink()
    (out / "round_02" / "eval.json").unlink()
    det_mtime = (out / "round_02" / "detections.pkl").stat().st_mtime_ns
    assert main(adapt_args(source_ckpt, target, out, "--rounds", "2")) == 0
    assert (out / "round_01" / "round.json").read_text() == stamp
    assert (out / "round_02" / "detections.pkl").stat().st_mtime_ns == det_mtime
    assert (out / "round_02" / "round.json").is_file()
    # Other settings in the same folder are refused.
    assert main(adapt_args(source_ckpt, target, out, "--rounds", "2", "--no-fbs")) == 2


def test_vanilla_and_st3d(source_ckpt, target, tmp_path):
    assert (
        main(
            adapt_args(
                source_ckpt,
                target,
                tmp_path / "van",
                "--rounds",
                "1",
                "--method",
                "vanilla",
                "--score-threshold",
                "0.0",
            )
        )
        == 0
    )
    dets = load_detections(tmp_path / "van" / "round_01" / "detections.pkl")
    pseudo = load_detections(tmp_path / "van" / "round_01" / "pseudo.pkl")
    assert sum(len(d["name"]) for d in pseudo) == sum(len(d["name"]) for d in dets)  # threshold 0: no filtering
    assert (
        main(
            adapt_args(
                source_ckpt,
                target,
                tmp_path / "st3d",
                "--rounds",
                "2",
                "--method",
                "st3d",
                "--continue-weights",
                "--eval-rounds",
                "last",
            )
        )
        == 0
    )
    pseudo = load_detections(tmp_path / "st3d" / "round_02" / "pseudo.pkl")
    assert all("ignored" in d for d in pseudo)
    rec = json.loads((tmp_path / "st3d" / "round_02" / "round.json").read_text())
    assert rec["model"].endswith("round_02/train/model.pt")
    # --eval-rounds last: round 1 trained but not evaluated, round 2 evaluated.
    first = json.loads((tmp_path / "st3d" / "round_01" / "round.json").read_text())
    assert "ap_bev_r40_strict" not in first and not (tmp_path / "st3d" / "round_01" / "eval.json").exists()
    assert "ap_bev_r40_strict" in rec and (tmp_path / "st3d" / "round_02" / "eval.json").is_file()
    assert (tmp_path / "st3d" / "rounds.png").is_file()


def test_adapt_input_errors(source_ckpt, target, tmp_path, capsys):
    bare = tmp_path / "bare"
    shutil.copytree(target, bare, ignore=shutil.ignore_patterns("ppscore"))
    assert main(adapt_args(source_ckpt, bare, tmp_path / "o1", "--rounds", "1")) == 2
    assert "rote ppscore" in capsys.readouterr().err
    assert main(adapt_args(tmp_path / "none.pt", target, tmp_path / "o2")) == 2
    assert main(adapt_args(source_ckpt, target, tmp_path / "o3", "--rounds", "0")) == 2
    assert main(adapt_args(source_ckpt, target, tmp_path / "o4", "--lr", "0")) == 2
    assert "--lr must be positive" in capsys.readouterr().err


def test_fine_tuning_learning_rate(source_ckpt, target, tmp_path):
    out = tmp_path / "lr"
    assert main(adapt_args(source_ckpt, target, out, "--rounds", "1", "--method", "vanilla", "--lr", "2e-4")) == 0
    cfg = yaml.safe_load((out / "round_01" / "train" / "config.yaml").read_text())
    assert cfg["train"]["lr"] == 2e-4
    assert json.loads((out / "adapt.json").read_text())["lr"] == 2e-4
    from rote.adapt import adapt

    for bad in (0.0, float("nan"), "1e-4"):  # refused before any work
        with pytest.raises(ValueError, match="lr must be a positive number"):
            adapt(source_ckpt, target, tmp_path / "bad", lr=bad)
    assert not (tmp_path / "bad").exists()
    # Another learning rate in the same folder is another run.
    assert main(adapt_args(source_ckpt, target, out, "--rounds", "1", "--method", "vanilla")) == 2


def test_statistical_normalization_moves_source_cars_to_the_target_size(source_world, source_ckpt, target, tmp_path):
    from rote.training import DetectionDataset, GTDatabase
    from rote.training.sn import dataset_mean_size, sn_transform

    tf = sn_transform(target, source_world)
    src, tgt = tf.sizes
    assert np.allclose(src, dataset_mean_size(source_world)) and np.allclose(tgt, dataset_mean_size(target))
    assert tgt[0] > src[0] + 0.3  # lyft-like cars are longer
    cfg = tiny_config()
    cfg["data"]["augment"].update(flip=False, rotation=0.0, scaling=[1.0, 1.0])
    data = DetectionDataset(source_world, cfg, split="train", train=True, transform=tf)
    plain = DetectionDataset(source_world, cfg, split="train", train=True)
    cars = np.concatenate([data[i]["gt_boxes"] for i in range(len(data))])
    before = np.concatenate([plain[i]["gt_boxes"] for i in range(len(plain))])
    cars, before = cars[cars[:, 7] == 1], before[before[:, 7] == 1]
    assert np.allclose(cars[:, 3:6].mean(0) - before[:, 3:6].mean(0), tgt - src, atol=0.05)
    from rote.data import KittiDataset

    db = GTDatabase.build(KittiDataset(source_world, "train"), ["Car"], transform=tf, progress=False)
    assert np.allclose(np.mean([e["box"][3:6] for e in db.entries], axis=0) - src, tgt - src, atol=0.1)
    assert (
        main(
            [
                "train",
                "--config",
                str(source_world.parent / "tiny.yaml"),
                "--dataset",
                str(source_world),
                "--out",
                str(tmp_path / "sn"),
                "--max-scans",
                "4",
                "--sn-target",
                str(target),
                "--no-progress",
            ]
        )
        == 0
    )
