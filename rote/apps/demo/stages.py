"""The stages of `rote demo` (:func:`stages_of`, the graph) and what each
computes (the ``_run_*`` functions). Every stage reads the settings of
:mod:`rote.apps.demo.settings` and the folders of the stages it depends
on, and writes its own folder (:mod:`rote.apps.demo.runner`)."""

from __future__ import annotations

import json
import os
import shutil
from functools import partial
from pathlib import Path

import numpy as np

from rote.adapt import AdaptRun, EvalFolder, adapt, predict_and_evaluate, predict_once
from rote.apps.demo.runner import Context, Stage, say
from rote.apps.demo.settings import (
    ADAPT_RUNS,
    MAIN_RUNS,
    SIZE_SCANS,
    SOURCE_VAL_SEED,
    model_config,
    pvrcnn_config,
    world_overrides,
    world_spec,
)
from rote.utils.atomic import atomic_write_text

CLASSES = ("Car", "Pedestrian", "Cyclist")
# The stages of the PV-RCNN rows are those of PointRCNN's with this prefix.
PVRCNN = "pvrcnn_"


def adapt_run(folder: Path) -> AdaptRun:
    """The run folder of :func:`rote.adapt.adapt` in a self-training stage's folder."""
    return AdaptRun(folder / "run")


# --------------------------------------------------------------------------- the graph


def stages_of(s: dict) -> list[Stage]:
    """The stage graph of the settings, in an order that runs every stage
    after the stages it reads."""
    out = _world_stages(s) + _pointrcnn_stages(s, model_config(s))
    for run in s["runs"]:
        # The ablation rows (Table 3) report the last round only: evaluating
        # their earlier rounds would cost a pass over target val each.
        spec = ADAPT_RUNS[run] if run in MAIN_RUNS else {**ADAPT_RUNS[run], "eval_rounds": "last"}
        out.append(_adapt_stage(s, run, spec))
    out.append(
        Stage(
            "size",
            ("source_model", "source_val", "target", "in_domain", "adapt-rote-da"),
            {"scans_per_set": SIZE_SCANS},
            _run_size,
        )
    )
    if s["pvrcnn_runs"]:
        out += _pvrcnn_stages(s, pvrcnn_config(s))
    return out


def _world_stages(s: dict) -> list[Stage]:
    """The simulated source and target worlds and the target's PP-scores."""
    seed = s["seed"]
    return [
        Stage(
            "source",
            (),
            {"world": s["source"], "spec": world_spec(s["source"]), "seed": seed},
            partial(_run_world, "source"),
        ),
        Stage(
            "target",
            (),
            {"world": s["target"], "spec": world_spec(s["target"]), "seed": seed},
            partial(_run_world, "target"),
        ),
        Stage("ppscore", ("target",), dict(s["ppscore"]), _run_ppscore),
    ]


def _pointrcnn_stages(s: dict, cfg: dict) -> list[Stage]:
    """PointRCNN's source model and the rows that are not self-training: the
    source model at home and on the target, In Domain, SN."""
    return [
        _source_model_stage(s, "", cfg, s["source_epochs"], "pointrcnn"),
        Stage(
            "source_val",
            ("source_model",),
            {"world": s["source_val"], "spec": world_spec(s["source_val"]), "seed": s["seed"] + SOURCE_VAL_SEED},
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


def _pvrcnn_stages(s: dict, cfg: dict) -> list[Stage]:
    """PV-RCNN's source model, its No Adaptation and its self-training runs."""
    pv = PVRCNN
    out = [
        _source_model_stage(s, pv, cfg, s["pvrcnn_epochs"], "pvrcnn"),
        Stage(
            pv + "no_adaptation",
            (pv + "source_model", "target"),
            {"max_scans": s["max_target_scans"]},
            partial(_run_no_adaptation, prefix=pv),
        ),
    ]
    for run in s["pvrcnn_runs"]:
        spec = {**ADAPT_RUNS[run], "fbs": False}  # PV-RCNN has no FB-S (docs/method.md §5)
        out.append(_adapt_stage(s, run, spec, prefix=pv))
    return out


def _source_model_stage(s: dict, prefix: str, cfg: dict, epochs, detector: str) -> Stage:
    return Stage(
        prefix + "source_model",
        ("source",),
        {
            "config": cfg,
            "epochs": epochs,
            "max_scans": s["max_source_scans"],
            "split": s["source"].get("split", "train"),
        },
        partial(_run_source_model, config=cfg, epochs=epochs, detector=detector),
    )


def _adapt_stage(s: dict, run: str, spec: dict, prefix: str = "") -> Stage:
    """Self-training `run` with `spec` (rote.adapt.adapt's arguments) from the
    source model of the PointRCNN stages (prefix "") or the PV-RCNN ones."""
    common = {
        "rounds": s["rounds"],
        "epochs_per_round": s["epochs_per_round"],
        "max_scans": s["max_target_scans"],
        "lr": s["self_training_lr"],
    }
    return Stage(
        f"{prefix}adapt-{run}",
        ("source", prefix + "source_model", "ppscore", prefix + "no_adaptation"),
        {**spec, **common},
        partial(_run_adapt, spec, prefix=prefix),
    )


# --------------------------------------------------------------------------- stage functions


def _simulate(w: dict, seed: int, folder: Path, ctx: Context) -> dict:
    from rote.data import KittiDataset
    from rote.sim import get_preset, simulate

    preset = get_preset(w["preset"], **world_overrides(w))
    res = simulate(folder / "data", preset, seed=seed, progress=ctx.progress)
    splits = {sp: len(KittiDataset(folder / "data", sp)) for sp in ("train", "val")}
    return {"preset": w["preset"], "scans": res.frames, "splits": splits}


def _run_world(side: str, ctx: Context, folder: Path) -> dict:
    return _simulate(ctx.settings[side], ctx.settings["seed"], folder, ctx)


def _evaluate(model_path, root, split: str, folder: Path, ctx: Context) -> dict:
    """The model on split `split` of `root`: val_result.pkl, eval.json and
    eval.txt in `folder` (:func:`rote.adapt.predict_and_evaluate`); its
    AP_BEV (R40, strict, 0-80 m) by class."""
    from rote.data import KittiDataset

    dataset = KittiDataset(root, split)
    result = predict_and_evaluate(
        model_path, dataset, EvalFolder(folder), classes=CLASSES, device=ctx.device, progress=ctx.progress
    )
    return {c: result.ap("bev", c, "0-80") for c in CLASSES}


def _run_source_val(ctx: Context, folder: Path) -> dict:
    """The source model on every scan of a held-out world of the source's
    domain: the AP it has where there is no domain gap."""
    info = _simulate(ctx.settings["source_val"], ctx.settings["seed"] + SOURCE_VAL_SEED, folder, ctx)
    return {**info, "ap_bev_0_80": _evaluate(_source_ckpt(ctx), folder / "data", "trainval", folder, ctx)}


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
        say(format_report(res.report))
    return {"scored": len(res.scored), "dropped": len(res.dropped)}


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
    """The source model on target val (No Adaptation) and on target train
    (train_detections.pkl: round 1's detections of the self-training runs)."""
    from rote.data import KittiDataset

    ckpt = _source_ckpt(ctx, prefix)
    target = ctx.data("target")
    ap = _evaluate(ckpt, target, "val", folder, ctx)
    predict_once(
        ckpt,
        KittiDataset(target, "train"),
        folder / "train_detections.pkl",
        frame_ids=_target_train_ids(ctx),
        device=ctx.device,
        progress=ctx.progress,
    )
    return {"ap_bev_0_80": ap}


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
    return {"ap_bev_0_80": _evaluate(path, target, "val", folder, ctx)}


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
    return {
        "ap_bev_0_80": _evaluate(path, target, "val", folder, ctx),
        "source_car_size": [float(x) for x in src_size],
        "target_car_size": [float(x) for x in tgt_size],
    }


def _run_adapt(run: dict, ctx: Context, folder: Path, prefix: str = "") -> dict:
    """Self-training with `run` (an ADAPT_RUNS entry) from the source model of
    the PointRCNN stages (prefix "") or the PV-RCNN ones ("pvrcnn_")."""
    s = ctx.settings
    runs = adapt_run(folder)
    # Round 0 (the source model on target val) and round 1's detections (the
    # source model on target train) are the no_adaptation stage's: shared by
    # every run rather than computed again for each.
    na = ctx.folders[prefix + "no_adaptation"]
    for src, dst in (
        (EvalFolder(na).val_result, runs.round(0).val_result),
        (na / "train_detections.pkl", runs.round(1).detections),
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
        runs.folder,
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
    last = adapt_run(ctx.folders["adapt-rote-da"]).round(ctx.settings["rounds"]).model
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
