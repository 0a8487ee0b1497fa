"""`rote demo`: the paper's experiment end to end on the built-in worlds.

Stages (each one a folder ``OUT/cache/<stage>-<key>/``; the key is a hash of
the settings the stage reads and of the keys of the stages it reads from, so
a changed setting gives new folders for exactly the stages that depend on
it, and a rerun reuses every folder whose key is unchanged):

    source          simulate the labelled source world (kitti-like)
    target          simulate the unlabelled target world (lyft-like), train/val geographically disjoint
    ppscore         PP-scores of the target scans (the target linked in, plus ppscore/)
    source_model    PointRCNN trained on the source labels
    source_val      the source model on a held-out source-domain world (another seed): its AP without a
                    domain gap, against which No Adaptation shows how large the gap of each class is
    no_adaptation   the source model on the target: val (No Adaptation) and train (round 1's detections)
    in_domain       PointRCNN trained on the target's train labels (the upper reference), on target val;
                    `small` fine-tunes the source model on them (in_domain_init="source": a CPU
                    budget), `full` trains from scratch as the paper does
    sn              Statistical Normalization: the source model fine-tuned on source cars scaled to the
                    target's mean car size, on target val
    adapt-<run>     self-training on the target (rote.adapt): rote-da, vanilla, st3d and the ablation
                    variants pof, fbf_fbs, pof_fbs, pof_fbf
    size            the size diagnostic (rote.apps.diagnose): does the detector measure box sizes? The source
                    model on the held-out source world and on target val, In Domain and Rote-DA's last
                    round on target val
    pvrcnn_*        with `pvrcnn_runs` (the `full` preset, `rote demo --pvrcnn`): PV-RCNN trained on
                    the source (pvrcnn_source_model), its No Adaptation (pvrcnn_no_adaptation) and
                    self-training (pvrcnn_adapt-<run>; rote-da is PO-F + FB-F, PV-RCNN has no FB-S)

A stage is finished when its ``stage.json`` exists (written atomically,
last); an interrupted stage is resumed by the next run (simulation, PP-scores,
training and self-training all keep their finished parts). After the stages,
:mod:`rote.apps.report` writes ``OUT/report.md`` and its figures.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from rote.utils.atomic import atomic_write_text
from rote.utils.checks import as_positive_number
from rote.utils.lockfile import holds_folder_lock

CLASSES = ("Car", "Pedestrian", "Cyclist")

# Self-training runs: rote.adapt.adapt arguments. The ablation rows of the
# paper's Table 3 (the row without any component is vanilla self-training).
ADAPT_RUNS = {
    "rote-da": {"method": "rote-da", "pof": True, "fbf": True, "fbs": True},
    "vanilla": {"method": "vanilla"},
    "st3d": {"method": "st3d"},
    "pof": {"method": "rote-da", "pof": True, "fbf": False, "fbs": False},
    "fbf_fbs": {"method": "rote-da", "pof": False, "fbf": True, "fbs": True},
    "pof_fbs": {"method": "rote-da", "pof": True, "fbf": False, "fbs": True},
    "pof_fbf": {"method": "rote-da", "pof": True, "fbf": True, "fbs": False},
}
MAIN_RUNS = ("rote-da", "vanilla", "st3d")
# The held-out source-domain world is simulated with the demo's seed plus
# this, so that its town and traffic share nothing with the source's.
SOURCE_VAL_SEED = 1000
# Self-training runs of PV-RCNN: no point-classification stage, so no FB-S
# (docs/method.md §5); its rote-da run is PO-F + FB-F.
PVRCNN_RUNS = ("rote-da", "vanilla", "st3d")
# The size diagnostic reads this many scans of each set it measures (the
# held-out source world; target val for three models), spread over the set:
# its passes per scan would cost over two minutes for all of them.
SIZE_SCANS = 80
ABLATION_RUNS = ("pof", "fbf_fbs", "pof_fbs", "pof_fbf")

# Demo sizes. `small`: a 2-core CPU in about 20 minutes; `full`: the
# paper's detector and the presets' default worlds (a GPU).
PRESETS = {
    "small": {
        "seed": 0,
        "source": {"preset": "kitti-like", "traversals": 3, "route_length": 500.0, "split": "trainval"},
        # 165 m of each drive for train (112 scans) and 215 m for val
        # (146 scans): the intervals of a difference shrink with the number
        # of val objects (docs/experiments/2026-12-18-roi-size.md).
        "target": {"preset": "lyft-like", "traversals": 3, "route_length": 440.0, "val_fraction": 0.557},
        # The held-out source-domain world has the target's traffic, so that
        # the gap of a class is measured at the target's prevalence (AP
        # rises with the share of true objects among the candidates).
        "source_val": {"preset": "kitti-like", "traversals": 3, "route_length": 300.0, "traffic_of": "lyft-like"},
        "ppscore": {"mode": "map", "radius": 0.3},
        "config": "small",
        "config_overrides": {},
        "source_epochs": 8,
        "max_source_scans": None,
        "in_domain_epochs": 4,
        "in_domain_init": "source",
        "sn_epochs": 1,
        "rounds": 2,
        "epochs_per_round": 1,
        # One round over 112 target scans is a few dozen steps; at the
        # configs' learning rates (docs/method.md §5) such a round degrades
        # the source model even on its own filtered detections (docs/demo.md,
        # "Presets"). Both detectors.
        "self_training_lr": 1e-4,
        "max_target_scans": None,
        # The ablation rows (Table 3) would take the preset past its 20
        # minutes on 2 cores: `rote demo --ablation` runs them.
        "runs": list(MAIN_RUNS),
        # PV-RCNN rows: off here (its source training alone is most of the
        # preset's time on 2 cores); `rote demo --pvrcnn` adds rote-da and vanilla.
        "pvrcnn_runs": [],
        "pvrcnn_config": "small",
        "pvrcnn_epochs": None,
    },
    "full": {
        "seed": 0,
        "source": {"preset": "kitti-like", "traversals": 5, "route_length": 500.0, "split": "trainval"},
        "target": {"preset": "lyft-like", "traversals": 5, "route_length": 500.0},
        "source_val": {"preset": "kitti-like", "traversals": 3, "route_length": 500.0, "traffic_of": "lyft-like"},
        "ppscore": {"mode": "map", "radius": 0.3},
        "config": "paper",
        "config_overrides": {},
        "source_epochs": None,
        "max_source_scans": None,
        "in_domain_epochs": None,
        "in_domain_init": "scratch",
        "sn_epochs": 2,
        "rounds": 10,
        "epochs_per_round": 1,
        "self_training_lr": None,  # the config's: 1.5e-3, as the paper
        "max_target_scans": None,
        "runs": list(ADAPT_RUNS),
        "pvrcnn_runs": ["rote-da", "vanilla"],
        "pvrcnn_config": "paper",
        "pvrcnn_epochs": None,
    },
}


def demo_settings(preset: str = "small", **overrides) -> dict:
    """The settings of a demo preset with top-level fields replaced."""
    if preset not in PRESETS:
        raise ValueError(f"unknown demo preset {preset!r}; choose from {', '.join(PRESETS)}")
    s = copy.deepcopy(PRESETS[preset])
    bad = sorted(set(overrides) - set(s))
    if bad:
        raise ValueError(f"unknown demo setting(s) {', '.join(bad)}; settings: {', '.join(sorted(s))}")
    s.update(copy.deepcopy(overrides))
    s["preset"] = preset
    check_settings(s)
    return s


def check_settings(s: dict) -> None:
    def positive_int(name, allow_none=False):
        v = s[name]
        if v is None and allow_none:
            return
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")

    if isinstance(s["seed"], bool) or not isinstance(s["seed"], int) or s["seed"] < 0:
        raise ValueError(f"seed must be a non-negative integer, got {s['seed']!r}")
    positive_int("rounds")
    positive_int("epochs_per_round")
    positive_int("sn_epochs")
    if s["self_training_lr"] is not None:
        as_positive_number(s["self_training_lr"], "self_training_lr")
    for name in ("source_epochs", "in_domain_epochs", "max_source_scans", "max_target_scans", "pvrcnn_epochs"):
        positive_int(name, allow_none=True)
    if s["in_domain_init"] not in ("source", "scratch"):
        raise ValueError(f"in_domain_init must be 'source' or 'scratch', got {s['in_domain_init']!r}")
    unknown = [r for r in s["runs"] if r not in ADAPT_RUNS]
    if unknown:
        raise ValueError(f"unknown self-training run(s) {', '.join(unknown)}; known: {', '.join(ADAPT_RUNS)}")
    if "rote-da" not in s["runs"]:
        raise ValueError("the runs must include rote-da")
    bad = [r for r in s["pvrcnn_runs"] if r not in PVRCNN_RUNS]
    if bad:
        raise ValueError(f"unknown PV-RCNN self-training run(s) {', '.join(bad)}; known: {', '.join(PVRCNN_RUNS)}")
    if s["pvrcnn_runs"] and "rote-da" not in s["pvrcnn_runs"]:
        raise ValueError("pvrcnn_runs must include rote-da (or be empty: no PV-RCNN rows)")
    for side in ("source", "target", "source_val"):
        from rote.sim import get_preset

        w = s[side]
        get_preset(w["preset"], **_world_overrides(w))  # a clear error for a bad world now


def _world_overrides(w: dict) -> dict:
    from rote.sim import get_preset

    out = {k: w[k] for k in ("traversals", "route_length") if w.get(k) is not None}
    if w.get("azimuth_steps"):
        base = get_preset(w["preset"])
        out["lidar"] = dataclasses.replace(base.lidar, azimuth_steps=int(w["azimuth_steps"]))
    for k in ("val_fraction", "split_gap"):
        if w.get(k) is not None:
            out[k] = w[k]
    if w.get("traffic_of"):
        out["traffic"] = get_preset(w["traffic_of"]).traffic
    return out


def _world_spec(w: dict) -> str:
    """A digest of the resolved world preset: a change to a preset's sizes,
    sensor or town in the code gives the world (and what reads it) a new key."""
    from rote.sim import get_preset

    return _digest(dataclasses.asdict(get_preset(w["preset"], **_world_overrides(w))))


def model_config(s: dict) -> dict:
    """The detector config of the demo: the named config, the overrides
    (nested dicts merged), the demo's seed."""
    from rote.models import load_config

    cfg = load_config(s["config"])

    def merge(dst, src, where):
        for k, v in src.items():
            if k not in dst:
                raise ValueError(f"config_overrides: unknown key {where}{k}")
            if isinstance(v, dict) and isinstance(dst[k], dict):
                merge(dst[k], v, f"{where}{k}.")
            else:
                dst[k] = copy.deepcopy(v)

    merge(cfg, s["config_overrides"], "")
    cfg["train"]["seed"] = int(s["seed"])
    return load_config(cfg)


def pvrcnn_config(s: dict) -> dict:
    """The PV-RCNN config of the demo (`pvrcnn_config`) with the demo's seed."""
    from rote.models.pvrcnn import load_pvrcnn_config

    cfg = load_pvrcnn_config(s["pvrcnn_config"])
    cfg["train"]["seed"] = int(s["seed"])
    return load_pvrcnn_config(cfg)


# --------------------------------------------------------------------------- stages


@dataclass
class Stage:
    name: str
    deps: tuple
    settings: dict
    run: Callable  # run(ctx: Context, folder: Path) -> dict (what stage.json records)


@dataclass
class Context:
    """What a stage function sees: the settings, the folders of finished
    stages, the device, whether to show progress."""

    settings: dict
    folders: dict = field(default_factory=dict)
    device: str | None = None
    progress: bool = True

    def data(self, stage: str) -> Path:
        return self.folders[stage] / "data"


def _digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def stages_of(s: dict) -> list[Stage]:
    """The stage graph of the settings, in an order that runs every stage
    after the stages it reads."""
    cfg = model_config(s)
    seed = s["seed"]
    adapt_common = {
        "rounds": s["rounds"],
        "epochs_per_round": s["epochs_per_round"],
        "max_scans": s["max_target_scans"],
        "lr": s["self_training_lr"],
    }
    out = [
        Stage(
            "source",
            (),
            {"world": s["source"], "spec": _world_spec(s["source"]), "seed": seed},
            partial(_run_world, "source"),
        ),
        Stage(
            "target",
            (),
            {"world": s["target"], "spec": _world_spec(s["target"]), "seed": seed},
            partial(_run_world, "target"),
        ),
        Stage("ppscore", ("target",), dict(s["ppscore"]), _run_ppscore),
        Stage(
            "source_model",
            ("source",),
            {
                "config": cfg,
                "epochs": s["source_epochs"],
                "max_scans": s["max_source_scans"],
                "split": s["source"].get("split", "train"),
            },
            partial(_run_source_model, config=cfg, epochs=s["source_epochs"], detector="pointrcnn"),
        ),
        Stage(
            "source_val",
            ("source_model",),
            {"world": s["source_val"], "spec": _world_spec(s["source_val"]), "seed": seed + SOURCE_VAL_SEED},
            _run_source_val,
        ),
        Stage("no_adaptation", ("source_model", "target"), {"max_scans": s["max_target_scans"]}, _run_no_adaptation),
        Stage(
            "in_domain",
            ("target", "source_model") if s["in_domain_init"] == "source" else ("target",),
            {"config": cfg, "epochs": s["in_domain_epochs"], "init": s["in_domain_init"]},
            _run_in_domain,
        ),
        Stage(
            "sn",
            ("source", "source_model", "target"),
            {"epochs": s["sn_epochs"], "split": s["source"].get("split", "train")},
            _run_sn,
        ),
    ]
    for run in s["runs"]:
        # The ablation rows (Table 3) report the last round only: evaluating
        # their earlier rounds would cost a pass over target val each.
        spec = ADAPT_RUNS[run] if run in MAIN_RUNS else {**ADAPT_RUNS[run], "eval_rounds": "last"}
        out.append(
            Stage(
                f"adapt-{run}",
                ("source", "source_model", "ppscore", "no_adaptation"),
                {**spec, **adapt_common},
                partial(_run_adapt, spec),
            )
        )
    out.append(
        Stage(
            "size",
            ("source_model", "source_val", "target", "in_domain", "adapt-rote-da"),
            {"scans_per_set": SIZE_SCANS},
            _run_size,
        )
    )
    if s["pvrcnn_runs"]:
        pv, pv_cfg = "pvrcnn_", pvrcnn_config(s)
        out.append(
            Stage(
                pv + "source_model",
                ("source",),
                {
                    "config": pv_cfg,
                    "epochs": s["pvrcnn_epochs"],
                    "max_scans": s["max_source_scans"],
                    "split": s["source"].get("split", "train"),
                },
                partial(_run_source_model, config=pv_cfg, epochs=s["pvrcnn_epochs"], detector="pvrcnn"),
            )
        )
        out.append(
            Stage(
                pv + "no_adaptation",
                (pv + "source_model", "target"),
                {"max_scans": s["max_target_scans"]},
                partial(_run_no_adaptation, prefix=pv),
            )
        )
        for run in s["pvrcnn_runs"]:
            spec = {**ADAPT_RUNS[run], "fbs": False}  # PV-RCNN has no FB-S (docs/method.md §5)
            out.append(
                Stage(
                    f"{pv}adapt-{run}",
                    ("source", pv + "source_model", "ppscore", pv + "no_adaptation"),
                    {**spec, **adapt_common},
                    partial(_run_adapt, spec, prefix=pv),
                )
            )
    return out


def stage_keys(stages: list[Stage]) -> dict:
    keys = {}
    for st in stages:
        keys[st.name] = _digest({"stage": st.name, "settings": st.settings, "inputs": {d: keys[d] for d in st.deps}})
    return keys


def _cpu_seconds() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _say(msg: str) -> None:
    print(msg, flush=True)


@holds_folder_lock("out")  # one run per folder
def run_demo(out, settings: dict, *, only=None, redo=(), device=None, progress=True, report=True) -> dict:
    """Run (or resume) the demo into `out`; returns ``{"stages": {name:
    record}, "report": path or None}``. `only`: stage names to run (with
    the stages they read); `redo`: stage names whose folders are deleted and
    computed again."""
    check_settings(settings)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder; choose another --out")
    stages = stages_of(settings)
    by_name = {st.name: st for st in stages}
    keys = stage_keys(stages)
    for name in list(only or ()) + list(redo):
        if name not in by_name:
            raise ValueError(f"unknown stage {name!r}; stages: {', '.join(by_name)}")
    wanted = set(by_name)
    if only:
        wanted = set()
        todo = list(only)
        while todo:
            n = todo.pop()
            if n not in wanted:
                wanted.add(n)
                todo.extend(by_name[n].deps)
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    ctx = Context(settings, device=device, progress=progress)
    records = {}
    plan = [st for st in stages if st.name in wanted]
    t_all = time.perf_counter()
    for i, st in enumerate(plan, 1):
        folder = cache / f"{st.name}-{keys[st.name]}"
        ctx.folders[st.name] = folder
        marker = folder / "stage.json"
        if st.name in redo and folder.exists():
            shutil.rmtree(folder)
        if marker.is_file():
            rec = json.loads(marker.read_text())
            rec["status"] = "reused"
            records[st.name] = rec
            _say(f"[{i}/{len(plan)}] {st.name}: reused ({folder.name}, {rec['wall_s']:.0f} s when it ran)")
            continue
        _say(f"[{i}/{len(plan)}] {st.name}: running in {folder}")
        folder.mkdir(parents=True, exist_ok=True)
        atomic_write_text(
            folder / "settings.json",
            json.dumps(
                {
                    "stage": st.name,
                    "key": keys[st.name],
                    "settings": st.settings,
                    "inputs": {d: keys[d] for d in st.deps},
                },
                indent=1,
                default=str,
            ),
        )
        t0, c0 = time.perf_counter(), _cpu_seconds()
        info = st.run(ctx, folder) or {}
        rec = {
            "stage": st.name,
            "key": keys[st.name],
            "folder": folder.name,
            "deps": list(st.deps),
            "wall_s": time.perf_counter() - t0,
            "cpu_s": _cpu_seconds() - c0,
            "finished": time.time(),
            "device": device or _default_device(),
            "info": info,
        }
        atomic_write_text(marker, json.dumps(rec, indent=1, default=str))
        rec["status"] = "ran"
        records[st.name] = rec
        _say(f"[{i}/{len(plan)}] {st.name}: done in {rec['wall_s']:.0f} s (CPU {rec['cpu_s']:.0f} s)")
    run_info = {
        "settings": settings,
        "keys": keys,
        "stages": records,
        "wall_s": time.perf_counter() - t_all,
        "argv": sys.argv,
    }
    atomic_write_text(out / "demo.json", json.dumps(run_info, indent=1, default=str))
    path = None
    if report and set(by_name) <= set(records):
        from rote.apps.report import write_report

        path = write_report(out, settings, {n: cache / r["folder"] for n, r in records.items()}, records, echo=True)
    elif report:
        _say("(report not written: not every stage ran; run without --stages for the report)")
    return {"stages": records, "report": path}


def _default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


# --------------------------------------------------------------------------- stage functions


def _simulate(w: dict, seed: int, folder: Path, ctx: Context) -> dict:
    from rote.data import KittiDataset
    from rote.sim import get_preset, simulate

    preset = get_preset(w["preset"], **_world_overrides(w))
    res = simulate(folder / "data", preset, seed=seed, progress=ctx.progress)
    splits = {sp: len(KittiDataset(folder / "data", sp)) for sp in ("train", "val")}
    return {"preset": w["preset"], "scans": res.frames, "splits": splits}


def _run_world(side: str, ctx: Context, folder: Path) -> dict:
    return _simulate(ctx.settings[side], ctx.settings["seed"], folder, ctx)


def _run_source_val(ctx: Context, folder: Path) -> dict:
    """The source model on every scan of a held-out world of the source's
    domain: the AP it has where there is no domain gap."""
    info = _simulate(ctx.settings["source_val"], ctx.settings["seed"] + SOURCE_VAL_SEED, folder, ctx)
    data = folder / "data"
    dets = _predict_to(_source_ckpt(ctx), data, "trainval", folder / "val_result.pkl", ctx)
    return {**info, "ap_bev_0_80": _eval(dets, data, "trainval", folder)}


def _run_ppscore(ctx: Context, folder: Path) -> dict:
    from rote.method.ppscore_job import format_report, run_ppscore_job

    src = ctx.data("target").resolve()
    data = folder / "data"
    data.mkdir(exist_ok=True)
    for entry in src.iterdir():  # the target's files, linked; ppscore/ is this stage's own
        link = data / entry.name
        if entry.name != "ppscore" and not link.exists():
            link.symlink_to(entry, target_is_directory=entry.is_dir())
    p = ctx.settings["ppscore"]
    res = run_ppscore_job(data, mode=p["mode"], radius=p["radius"], progress=ctx.progress)
    if res.report is not None:
        _say(format_report(res.report))
    return {"scored": len(res.scored), "dropped": len(res.dropped)}


def _eval(dets, root, split, folder: Path) -> dict:
    """AP by depth range of `dets` on split `split` of `root`: eval.json
    (RangeResult.to_dict) and eval.txt in `folder`."""
    from rote.data import KittiDataset
    from rote.eval import annotations as eval_io
    from rote.eval.kitti import evaluate_by_range

    ds = KittiDataset(root, split)
    gt = eval_io.read_label_dir(ds.data_dir / "label_2", [str(d["frame_id"]) for d in dets])
    res = evaluate_by_range(gt, dets, CLASSES)
    atomic_write_text(folder / "eval.json", json.dumps(res.to_dict(), indent=1))
    atomic_write_text(folder / "eval.txt", res.table(recall_points=(40,)) + "\n")
    return {c: res.ap("bev", c, "0-80") for c in CLASSES}


def _predict_to(model_path, root, split, path: Path, ctx: Context, frame_ids=None):
    from rote.data.detections import load_detections, save_detections
    from rote.models.detectors import load_model
    from rote.training import predict

    if path.is_file():
        return load_detections(path)
    model = load_model(model_path, map_location=ctx.device or "cpu")  # PointRCNN or PV-RCNN
    from rote.data import KittiDataset

    dets = predict(
        model, KittiDataset(root, split), frame_ids=frame_ids, batch_size=4, device=ctx.device, progress=ctx.progress
    )
    save_detections(dets, path)
    return dets


def _source_ids(ctx: Context, split: str, max_scans):
    from rote.data import KittiDataset

    ids = KittiDataset(ctx.data("source"), split).frame_ids
    return ids[:max_scans] if max_scans else None


def _run_source_model(ctx: Context, folder: Path, *, config: dict, epochs, detector: str) -> dict:
    """Train a detector (PointRCNN or PV-RCNN) with `config` on the source."""
    from rote.training import train

    s = ctx.settings
    split = s["source"].get("split", "train")
    path = train(
        config,
        ctx.data("source"),
        folder / "train",
        split=split,
        epochs=epochs,
        device=ctx.device,
        progress=ctx.progress,
        frame_ids=_source_ids(ctx, split, s["max_source_scans"]),
        detector=detector,
    )
    return {"model": str(path)}


def _source_ckpt(ctx: Context, prefix: str = "") -> Path:
    """The source model of the PointRCNN stages (prefix "") or the PV-RCNN ones ("pvrcnn_")."""
    return ctx.folders[prefix + "source_model"] / "train" / "model.pt"


def _target_train_ids(ctx: Context) -> list:
    from rote.data import KittiDataset

    ids = KittiDataset(ctx.data("target"), "train").frame_ids
    m = ctx.settings["max_target_scans"]
    return ids[:m] if m else list(ids)


def _run_no_adaptation(ctx: Context, folder: Path, prefix: str = "") -> dict:
    ckpt = _source_ckpt(ctx, prefix)
    target = ctx.data("target")
    val = _predict_to(ckpt, target, "val", folder / "val_result.pkl", ctx)
    _predict_to(ckpt, target, "train", folder / "train_detections.pkl", ctx, frame_ids=_target_train_ids(ctx))
    return {"ap_bev_0_80": _eval(val, target, "val", folder)}


def _run_in_domain(ctx: Context, folder: Path) -> dict:
    from rote.training import train

    s = ctx.settings
    target = ctx.data("target")
    init = _source_ckpt(ctx) if s["in_domain_init"] == "source" else None
    path = train(
        None if init else model_config(s),
        target,
        folder / "train",
        split="train",
        epochs=s["in_domain_epochs"],
        init=init,
        device=ctx.device,
        progress=ctx.progress,
    )
    val = _predict_to(path, target, "val", folder / "val_result.pkl", ctx)
    return {"ap_bev_0_80": _eval(val, target, "val", folder)}


def _run_sn(ctx: Context, folder: Path) -> dict:
    from rote.training import train
    from rote.training.sn import sn_transform

    s = ctx.settings
    split = s["source"].get("split", "train")
    source, target = ctx.data("source"), ctx.data("target")
    transform = sn_transform(target, source, source_split=split)
    src_size, tgt_size = transform.sizes
    path = train(
        None,
        source,
        folder / "train",
        split=split,
        init=_source_ckpt(ctx),
        epochs=s["sn_epochs"],
        device=ctx.device,
        progress=ctx.progress,
        transform=transform,
        frame_ids=_source_ids(ctx, split, s["max_source_scans"]),
    )
    val = _predict_to(path, target, "val", folder / "val_result.pkl", ctx)
    return {
        "ap_bev_0_80": _eval(val, target, "val", folder),
        "source_car_size": [float(x) for x in src_size],
        "target_car_size": [float(x) for x in tgt_size],
    }


def _run_adapt(run: dict, ctx: Context, folder: Path, prefix: str = "") -> dict:
    """Self-training with `run` (an ADAPT_RUNS entry) from the source model of
    the PointRCNN stages (prefix "") or the PV-RCNN ones ("pvrcnn_")."""
    from rote.adapt import adapt

    s = ctx.settings
    runs = folder / "run"
    # Round 0 (the source model on target val) and round 1's detections (the
    # source model on target train) are the no_adaptation stage's: shared by
    # every run rather than computed again for each.
    na = ctx.folders[prefix + "no_adaptation"]
    for src, dst in (
        (na / "val_result.pkl", runs / "round_00" / "val_result.pkl"),
        (na / "train_detections.pkl", runs / "round_01" / "detections.pkl"),
    ):
        if not dst.is_file():
            dst.parent.mkdir(parents=True, exist_ok=True)
            tmp = dst.with_name(f".{dst.name}.tmp")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
    from rote.method.refine import source_statistics

    # PO-F's caps from the built-in source's own class rates, not KITTI's.
    counts, scenes = source_statistics(ctx.data("source"), s["source"].get("split", "train"))
    records = adapt(
        _source_ckpt(ctx, prefix),
        ctx.data("ppscore"),
        runs,
        rounds=s["rounds"],
        method=run["method"],
        fbf=run.get("fbf", True),
        pof=run.get("pof", True),
        fbs=run.get("fbs", True),
        epochs_per_round=s["epochs_per_round"],
        max_scans=s["max_target_scans"],
        device=ctx.device,
        progress=ctx.progress,
        source_counts=counts,
        source_scenes=scenes,
        lr=s["self_training_lr"],
        eval_rounds=run.get("eval_rounds", "all"),
    )
    return {
        "rounds": len(records) - 1,
        "ap_bev_0_80_last": {c: v["0-80"] for c, v in records[-1]["ap_bev_r40_strict"].items()},
    }


def _run_size(ctx: Context, folder: Path) -> dict:
    """The size diagnostic (rote.apps.diagnose) of the source model on the held-out
    source world and on target val, and of In Domain and Rote-DA's last
    round on target val: size.json, {name: summary}."""
    from rote.apps.diagnose import diagnose_size
    from rote.data import KittiDataset

    def spread(root, split):
        ids = KittiDataset(root, split).frame_ids
        return [ids[int(i)] for i in np.unique(np.linspace(0, len(ids) - 1, min(SIZE_SCANS, len(ids))).round())]

    home, target = ctx.data("source_val"), ctx.data("target")
    home_ids, target_ids = spread(home, "trainval"), spread(target, "val")
    last = ctx.folders["adapt-rote-da"] / "run" / f"round_{ctx.settings['rounds']:02d}" / "train" / "model.pt"
    jobs = {
        "source_val": (_source_ckpt(ctx), home, "trainval", home_ids),
        "no_adaptation": (_source_ckpt(ctx), target, "val", target_ids),
        "in_domain": (ctx.folders["in_domain"] / "train" / "model.pt", target, "val", target_ids),
        "adapt-rote-da": (last, target, "val", target_ids),
    }
    out = {
        name: diagnose_size(ckpt, root, split=split, frame_ids=frames, progress=ctx.progress)
        for name, (ckpt, root, split, frames) in jobs.items()
    }
    atomic_write_text(folder / "size.json", json.dumps(out, indent=1))
    car = {name: out[name]["Car"]["0-30"] for name in out}
    return {
        "car_0_30_gt_roi_length": {
            k: v["gt_roi"]["length"].get("pred_mean") if v["n"] else None for k, v in car.items()
        },
        "car_0_30_stretch": {k: v.get("stretch_ratio") for k, v in car.items()},
    }
