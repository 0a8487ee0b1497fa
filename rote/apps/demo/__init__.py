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

The package: :mod:`~rote.apps.demo.runner` (stages, keys, cache folders,
the loop and its timing records), :mod:`~rote.apps.demo.settings` (the
presets and their checks), :mod:`~rote.apps.demo.stages` (the stage graph
and what each stage computes), and here :func:`run_demo`, which puts them
together.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from rote.apps.demo.runner import Context, Stage, run_stages, say, stage_keys
from rote.apps.demo.settings import (
    ABLATION_RUNS,
    ADAPT_RUNS,
    DEMO_PRESETS,
    MAIN_RUNS,
    PVRCNN_RUNS,
    SIZE_SCANS,
    SOURCE_VAL_SEED,
    check_settings,
    demo_settings,
    model_config,
    pvrcnn_config,
    read_preset,
)
from rote.apps.demo.stages import CLASSES, stages_of
from rote.utils.atomic import atomic_write_text
from rote.utils.lockfile import holds_folder_lock

__all__ = [
    "ABLATION_RUNS",
    "ADAPT_RUNS",
    "CLASSES",
    "DEMO_PRESETS",
    "MAIN_RUNS",
    "PVRCNN_RUNS",
    "SIZE_SCANS",
    "SOURCE_VAL_SEED",
    "Context",
    "Stage",
    "check_settings",
    "demo_settings",
    "read_preset",
    "model_config",
    "pvrcnn_config",
    "run_demo",
    "stage_keys",
    "stages_of",
]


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
    t_all = time.perf_counter()
    cache = out / "cache"
    records = run_stages(cache, stages, Context(settings, device=device, progress=progress), only=only, redo=redo)
    run_info = {
        "settings": settings,
        "keys": stage_keys(stages),
        "stages": records,
        "wall_s": time.perf_counter() - t_all,
        "argv": sys.argv,
    }
    atomic_write_text(out / "demo.json", json.dumps(run_info, indent=1, default=str))
    path = None
    if report and {st.name for st in stages} <= set(records):
        from rote.apps.report import write_report

        path = write_report(out, settings, {n: cache / r["folder"] for n, r in records.items()}, records, echo=True)
    elif report:
        say("(report not written: not every stage ran; run without --stages for the report)")
    return {"stages": records, "report": path}


def __getattr__(name):
    if name == "PRESETS":  # the old name (deprecated): rote.apps.demo.settings says so
        from rote.apps.demo import settings

        return settings.PRESETS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
