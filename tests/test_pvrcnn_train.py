"""PV-RCNN end to end on a tiny simulated world: its checkpoint format and the
detector registry, the data pipeline without point sampling, `rote train
--detector pvrcnn` (artefacts, resume), `rote predict` and `rote adapt`
(rote-da = PO-F + FB-F, FB-S refused)."""

import json
import shutil

import numpy as np
import pytest
import torch
import yaml
from _import_layouts import kitti_world
from test_pvrcnn import scene
from test_pvrcnn import tiny_config as tiny_pvrcnn_config

from rote.apps.cli import main
from rote.data import KittiDataset
from rote.data.detections import load_detections
from rote.method.ppscore_job import run_ppscore_job
from rote.models import PVRCNN, PointRCNN, get_detector, load_checkpoint, load_model, load_pvrcnn_config
from rote.models.detectors import resolve_detector
from rote.training import DetectionDataset, collate, train
from rote.training.data import PAD_COORDINATE, range_mask
from rote.training.trainer import save_checkpoint

LOSS_KEYS = ("rpn_cls", "rpn_box", "rpn_dir", "point_cls", "rcnn_cls", "rcnn_box", "rcnn_corner", "loss")


def tiny_config():
    cfg = tiny_pvrcnn_config()
    cfg["train"].update(epochs=2, batch_size=2)
    cfg["model"]["post"]["score_thresh"] = 0.0  # an untrained model: keep its boxes so adapt has some
    return cfg


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """test_train's tiny kitti-like world on a shorter route (19 train, 6 val
    scans: sparse convolutions are PV-RCNN's slow part on a CPU), with three
    traversals and PP-scores: the source and the target of the adaptation test."""
    root = kitti_world(tmp_path_factory.mktemp("pvrcnn") / "kitti", route_length=60.0, traversals=3)
    run_ppscore_job(root, mode="map", progress=False, report=False)
    return root


@pytest.fixture(scope="module")
def tiny_yaml(world):
    path = world.parent / "tiny_pvrcnn.yaml"
    path.write_text(yaml.safe_dump(tiny_config()))
    return path


def train_args(config, world, out, *extra, detector="pvrcnn"):
    chosen = ["--detector", detector] if detector else []
    return [
        "train",
        *chosen,
        "--config",
        str(config),
        "--dataset",
        str(world),
        "--out",
        str(out),
        "--max-scans",
        "4",
        "--no-progress",
        *extra,
    ]


@pytest.fixture(scope="module")
def trained(world, tiny_yaml):
    out = world.parent / "run"
    assert main(train_args(tiny_yaml, world, out)) == 0
    return out


# --------------------------------------------------------------------------- checkpoints and the registry


def test_checkpoint_round_trip_and_registry(tmp_path):
    torch.manual_seed(0)
    model = PVRCNN(tiny_pvrcnn_config()).eval()
    path = save_checkpoint(tmp_path / "pv.pt", model.checkpoint())
    assert load_checkpoint(path)["format"] == "rote.PVRCNN/1"
    again = load_model(path).eval()
    assert isinstance(again, PVRCNN)
    pts = scene(batch=1)["points"]
    with torch.no_grad():
        a, b = model({"points": pts})[0], again({"points": pts})[0]
    assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["scores"], b["scores"])
    with pytest.raises(ValueError, match="not a rote PointRCNN checkpoint .*rote.PVRCNN/1"):
        PointRCNN.from_checkpoint(path)
    torch.save({"format": "rote.VoteNet/1"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="format 'rote.VoteNet/1'"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a rote PVRCNN checkpoint"):
        PVRCNN.from_checkpoint({"format": "rote.PointRCNN/1"})

    assert get_detector("pvrcnn").model_class is PVRCNN and get_detector("pointrcnn").model_class is PointRCNN
    assert get_detector("pvrcnn").load_config("small") == load_pvrcnn_config("small")
    with pytest.raises(ValueError, match="unknown detector 'votenet'"):
        get_detector("votenet")
    # Which detector: the checkpoint's, else the config's, else PointRCNN; a mismatch is named.
    assert resolve_detector(config=tiny_pvrcnn_config()).name == "pvrcnn"
    assert resolve_detector(config="small").name == "pointrcnn"
    assert resolve_detector("pvrcnn", config="small").name == "pvrcnn"
    with pytest.raises(ValueError, match="checkpoint is for pvrcnn, not pointrcnn"):
        resolve_detector("pointrcnn", ckpt=model.checkpoint())


# --------------------------------------------------------------------------- data pipeline


def test_pipeline_keeps_every_point_and_pads_out_of_range(world):
    """A PV-RCNN config has no point sampling: samples keep every in-range
    point, and the padding collate adds to shorter scans changes no detection."""
    cfg = tiny_config()
    data = DetectionDataset(world, cfg, split="val", train=False)
    a, b = data[0], data[1]
    assert a["points"].shape[1] == 3 and len(a["points"]) != len(b["points"])
    assert range_mask(a["points"], cfg["data"]["point_range"]).all()
    batch = collate([a, b])
    short = int(np.argmin([len(a["points"]), len(b["points"])]))
    n = min(len(a["points"]), len(b["points"]))
    assert (batch["points"][short, n:] == PAD_COORDINATE).all()
    torch.manual_seed(0)
    model = PVRCNN(cfg).eval()
    with torch.no_grad():
        both = model(batch)[short]
        alone = model(collate([[a, b][short]]))[0]
    assert torch.allclose(both["boxes"], alone["boxes"], atol=1e-4)
    assert torch.allclose(both["scores"], alone["scores"], atol=1e-5)


# --------------------------------------------------------------------------- rote train / predict


def test_train_writes_pvrcnn_artefacts(trained):
    for name in (
        "config.yaml",
        "log.jsonl",
        "model.pt",
        "losses.png",
        "gt_database.pkl",
        "checkpoints/epoch_001.pt",
        "checkpoints/epoch_002.pt",
    ):
        assert (trained / name).is_file(), name
    assert load_pvrcnn_config(str(trained / "config.yaml")) == tiny_config()
    recs = [json.loads(line) for line in (trained / "log.jsonl").read_text().splitlines()]
    assert recs[0]["event"] == "start" and recs[0]["detector"] == "pvrcnn"
    iters = [r for r in recs if r["event"] == "iter"]
    assert iters and all(set(LOSS_KEYS) | {"rpn_fg", "point_fg", "roi_fg"} <= set(r) for r in iters)
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in iters)
    assert [r["epoch"] for r in recs if r["event"] == "epoch"] == [1, 2]
    final = load_checkpoint(trained / "model.pt")
    last = load_checkpoint(trained / "checkpoints" / "epoch_002.pt")
    assert final["format"] == last["format"] == "rote.PVRCNN/1"
    assert all(torch.equal(final["model"][k], last["model"][k]) for k in final["model"])
    assert isinstance(load_model(trained / "checkpoints" / "epoch_002.pt"), PVRCNN)


def test_resume_after_a_crash_gives_the_same_model(trained, world, tiny_yaml, tmp_path):
    crashed = tmp_path / "crashed"
    shutil.copytree(trained, crashed)
    (crashed / "model.pt").unlink()
    (crashed / "checkpoints" / "epoch_002.pt").unlink()  # died during epoch 2
    # The detector is inferred from the config file here.
    assert main(train_args(tiny_yaml, world, crashed, detector=None)) == 0
    starts = [json.loads(line) for line in (crashed / "log.jsonl").read_text().splitlines() if '"start"' in line]
    assert starts[-1]["epoch"] == 1
    a = load_checkpoint(trained / "model.pt")["model"]
    b = load_checkpoint(crashed / "model.pt")["model"]
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-5) for k in a)


def test_predict_writes_openpcdet_results(trained, world, tmp_path, capsys):
    out = tmp_path / "result.pkl"
    assert (
        main(
            [
                "predict",
                "--ckpt",
                str(trained / "model.pt"),
                "--dataset",
                str(world),
                "--split",
                "val",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    dets = load_detections(out)
    assert [d["frame_id"] for d in dets] == KittiDataset(world, "val").frame_ids
    assert sum(len(d["name"]) for d in dets) > 0
    for d in dets:
        n = len(d["name"])
        assert d["boxes_lidar"].shape == (n, 7) and d["score"].shape == (n,)
        assert d["dimensions"].shape == (n, 3) and d["location"].shape == (n, 3) and d["bbox"].shape == (n, 4)
        assert d["alpha"].shape == d["rotation_y"].shape == (n,)
        assert set(d["name"]) <= {"Car", "Pedestrian", "Cyclist"}
    capsys.readouterr()
    assert main(["eval", "--gt", str(world / "label_2"), "--det", str(out), "--by-range", "--classes", "Car"]) == 0
    assert "AP_BEV" in capsys.readouterr().out


def test_train_errors(world, tiny_yaml, tmp_path, capsys):
    with pytest.raises(ValueError, match="FB-S"):
        train(tiny_config(), world, tmp_path / "fbs", use_ppscore=True, progress=False)
    with pytest.raises(ValueError, match="unknown detector 'votenet'"):
        train(tiny_config(), world, tmp_path / "v", detector="votenet", progress=False)
    # A PV-RCNN config file named as PointRCNN's.
    assert main(train_args(tiny_yaml, world, tmp_path / "o", detector="pointrcnn")) == 2
    assert "config is for pvrcnn, not pointrcnn" in capsys.readouterr().err
    assert main(train_args(tiny_yaml, world, tmp_path / "o2", "--fbs")) == 2
    assert "FB-S" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", "--detector", "votenet", "--dataset", str(world), "--out", str(tmp_path / "o3")])


# --------------------------------------------------------------------------- rote adapt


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
        "--rounds",
        "1",
        "--no-progress",
        *extra,
    ]


def test_adapt_rote_da_is_pof_and_fbf_without_fbs(trained, world, tmp_path):
    out = tmp_path / "ada"
    assert main(adapt_args(trained / "model.pt", world, out, "--detector", "pvrcnn", "--method", "rote-da")) == 0
    settings = json.loads((out / "adapt.json").read_text())
    assert settings["detector"] == "pvrcnn" and settings["fbs"] is False
    assert settings["pof"] is True and settings["fbf"] is True
    rd = out / "round_01"
    for name in ("detections.pkl", "pseudo.pkl", "refine_report.txt", "val_result.pkl", "eval.json", "round.json"):
        assert (rd / name).is_file(), name
    report = (rd / "refine_report.txt").read_text()
    assert "FB-F on" in report and "PO-F on" in report
    assert load_checkpoint(rd / "train" / "model.pt")["format"] == "rote.PVRCNN/1"
    assert [json.loads(line)["round"] for line in (out / "log.jsonl").read_text().splitlines()] == [0, 1]
    # The detector is the checkpoint's without --detector: the same settings, so the finished run is kept.
    stamp = (rd / "round.json").read_text()
    assert main(adapt_args(trained / "model.pt", world, out)) == 0
    assert (rd / "round.json").read_text() == stamp


def test_adapt_refuses_fbs_and_a_wrong_detector(trained, world, tmp_path, capsys):
    from rote.adapt import adapt

    with pytest.raises(ValueError, match="FB-S needs PointRCNN's point classification stage"):
        adapt(trained / "model.pt", world, tmp_path / "a", rounds=1, fbs=True, progress=False)
    assert main(adapt_args(trained / "model.pt", world, tmp_path / "b", "--fbs")) == 2
    assert "FB-S" in capsys.readouterr().err
    assert main(adapt_args(trained / "model.pt", world, tmp_path / "c", "--detector", "pointrcnn")) == 2
    assert "checkpoint is for pvrcnn, not pointrcnn" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown detector"):
        adapt(trained / "model.pt", world, tmp_path / "d", rounds=1, detector="votenet", progress=False)
