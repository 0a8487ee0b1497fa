"""Detector configs that build on another with ``base:`` (rote/models/config.py)."""

import copy
import re

import pytest
import yaml

from rote.models import load_config, load_pvrcnn_config
from rote.models.config import CONFIG_DIR, read_yaml
from rote.models.detectors import detector_of_config, resolve_detector
from rote.training.data import VOXEL_PIPELINE, pipeline_config


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_shipped_small_configs_name_paper_as_their_base():
    for detector, loader in (("pointrcnn", load_config), ("pvrcnn", load_pvrcnn_config)):
        small = read_yaml(CONFIG_DIR / f"{detector}_small.yaml")
        assert small["base"] == f"{detector}_paper"
        assert "base" not in loader("small")  # a loaded config (a run folder's, a checkpoint's) is complete
        assert list(loader("small")) == list(loader("paper")) == ["model", "data", "train"]


def test_mappings_merge_and_lists_scalars_and_class_maps_replace(tmp_path):
    path = write(
        tmp_path / "mine.yaml",
        "base: small\n"
        "model:\n"
        "  classes: [Car]\n"
        "  mean_sizes: [[4.5, 1.8, 1.6]]\n"
        "  point_head: {cls_fc: [32]}\n"
        "  roi_head: {sampler: {roi_per_image: 16}}\n"
        "data:\n"
        "  augment: {gt_sampling: {per_class: {Car: 10}, min_points: {Car: 3}}}\n"
        "train: {epochs: 3}\n",
    )
    cfg = load_config(str(path))
    want = load_config("small")
    want["model"].update(classes=["Car"], mean_sizes=[[4.5, 1.8, 1.6]])
    want["model"]["point_head"]["cls_fc"] = [32]
    want["model"]["roi_head"]["sampler"]["roi_per_image"] = 16
    want["data"]["augment"]["gt_sampling"].update(per_class={"Car": 10}, min_points={"Car": 3})
    want["train"]["epochs"] = 3
    assert cfg == want and repr(cfg) == repr(want)  # the same keys in the same order
    assert "base" not in cfg


def test_null_replaces_like_any_value(tmp_path):
    path = write(tmp_path / "mine.yaml", "base: small\nmodel: {point_head: {cls_fc: null}}\n")
    message = f"{path}: config: model.point_head.cls_fc must be a list, got null"
    with pytest.raises(ValueError, match=re.escape(message)):
        load_config(str(path))


def test_bases_resolve_from_the_file_that_names_them(tmp_path, monkeypatch):
    write(tmp_path / "shared" / "long.yaml", "base: small\ntrain: {epochs: 30, lr: 0.001}\n")
    child = write(tmp_path / "runs" / "mine.yaml", "base: ../shared/long.yaml\ntrain: {lr: 0.002}\n")
    monkeypatch.chdir(tmp_path / "shared")  # not the folder of mine.yaml
    want = load_config("small")
    want["train"].update(epochs=30, lr=0.002)
    assert load_config(str(child)) == want
    write(tmp_path / "runs" / "abs.yaml", f"base: {tmp_path / 'shared' / 'long.yaml'}\n")
    assert load_config(str(tmp_path / "runs" / "abs.yaml"))["train"]["epochs"] == 30
    paper = load_config("paper")
    paper["train"]["epochs"] = 2
    for name in ("paper", "pointrcnn_paper"):  # a short name, a shipped file's name
        write(tmp_path / "p.yaml", f"base: {name}\ntrain: {{epochs: 2}}\n")
        assert load_config(str(tmp_path / "p.yaml")) == paper


def test_base_cycles_and_missing_bases_are_errors_naming_the_file(tmp_path):
    a = write(tmp_path / "a.yaml", "base: b.yaml\n")
    b = write(tmp_path / "b.yaml", "base: a.yaml\n")
    with pytest.raises(ValueError, match=re.escape(f"{b}: base 'a.yaml' makes a cycle ({a} -> {b} -> {a})")):
        load_config(str(a))
    me = write(tmp_path / "me.yaml", "base: me.yaml\n")
    with pytest.raises(ValueError, match="makes a cycle"):
        load_config(str(me))
    lost = write(tmp_path / "lost.yaml", "base: gone.yaml\ntrain: {epochs: 2}\n")
    message = f"{lost}: its base 'gone.yaml' is not a built-in config or a file ({tmp_path / 'gone.yaml'})"
    with pytest.raises(FileNotFoundError, match=re.escape(message)):
        load_config(str(lost))
    with pytest.raises(FileNotFoundError, match="its base 'medium'"):
        load_config(str(write(tmp_path / "m.yaml", "base: medium\n")))
    with pytest.raises(ValueError, match=re.escape(f"{tmp_path / 'n.yaml'}: base must name a built-in config")):
        load_config(str(write(tmp_path / "n.yaml", "base: [small]\n")))


def test_an_unknown_or_wrong_key_names_the_file_that_holds_it(tmp_path):
    mid = write(tmp_path / "mid.yaml", "base: small\nmodel: {point_head: {cls_fcc: [1]}}\n")
    child = write(tmp_path / "child.yaml", "base: mid.yaml\ntrain: {epochs: 2}\n")
    with pytest.raises(ValueError, match=re.escape(f"{mid}: config: unknown key model.point_head.cls_fcc")):
        load_config(str(child))
    write(mid, "base: small\n")
    write(child, "base: mid.yaml\ntrain: {epochs: 2.5}\n")
    with pytest.raises(ValueError, match=re.escape(f"{child}: config: train.epochs must be a whole number")):
        load_config(str(child))
    write(child, "base: mid.yaml\nmodel: {classes: [Car]}\n")  # three mean sizes for one class
    with pytest.raises(ValueError, match=re.escape(f"{child}: config: model.mean_sizes needs one")):
        load_config(str(child))
    with pytest.raises(ValueError, match="the given config: config: unknown key base"):
        load_config({"base": "small", **load_config("small")})  # a dict is a complete config


def test_a_file_without_base_is_complete(tmp_path):
    cfg = load_config("small")
    del cfg["train"]["lr"]
    path = write(tmp_path / "old.yaml", yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match=re.escape(f"{path}: config: missing key train.lr")):
        load_config(str(path))


def test_pvrcnn_configs_on_a_builtin(tmp_path):
    short = write(tmp_path / "short.yaml", "base: small\ntrain: {epochs: 3}\n")
    want = load_pvrcnn_config("small")
    want["train"]["epochs"] = 3
    assert load_pvrcnn_config(str(short)) == want
    assert detector_of_config(short) is None  # `small` is either detector's: the one asked for, else PointRCNN
    assert resolve_detector(config=short).name == "pointrcnn"
    assert resolve_detector("pvrcnn", config=short).name == "pvrcnn"
    named = write(tmp_path / "named.yaml", "base: pvrcnn_small\ntrain: {epochs: 3}\n")
    assert resolve_detector(config=named).name == "pvrcnn"
    assert load_pvrcnn_config(str(named)) == want
    own = write(tmp_path / "own.yaml", "base: small\nmodel: {voxel: {max_points_per_voxel: 4}}\n")
    assert detector_of_config(own).name == "pvrcnn"  # by its own model section
    with pytest.raises(ValueError, match=re.escape(f"{own}: config: unknown key model.voxel")):
        load_config(str(own))


def test_pvrcnn_pipeline_comes_from_its_yaml():
    assert VOXEL_PIPELINE == read_yaml(CONFIG_DIR / "pvrcnn_pipeline.yaml")
    assert VOXEL_PIPELINE["data"]["num_points"] is None and VOXEL_PIPELINE["train"] == {"workers": 0, "log_every": 10}
    cfg = load_pvrcnn_config("small")
    pipe = pipeline_config(cfg)
    assert pipe["data"]["augment"] == VOXEL_PIPELINE["data"]["augment"]
    assert pipe["model"] == cfg["model"] and pipe["data"]["point_range"] == cfg["data"]["point_range"]
    cars = copy.deepcopy(cfg)
    cars["model"]["classes"] = ["Car"]
    assert pipeline_config(cars)["data"]["augment"]["gt_sampling"]["per_class"] == {"Car": 15}
    assert pipeline_config(load_config("small")) == load_config("small")  # PointRCNN configs have it all
