"""The settings of `rote demo`: the presets (``small``, ``full``), their
checks, and the world and detector configs that they name.

A setting is part of the key of every stage that reads it
(:mod:`rote.apps.demo.runner`), so a changed value recomputes only those.
"""

from __future__ import annotations

import copy
import dataclasses

from rote.apps.demo.runner import digest
from rote.utils.checks import as_positive_number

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
        get_preset(w["preset"], **world_overrides(w))  # a clear error for a bad world now


def world_overrides(w: dict) -> dict:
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


def world_spec(w: dict) -> str:
    """A digest of the resolved world preset: a change to a preset's sizes,
    sensor or town in the code gives the world (and what reads it) a new key."""
    from rote.sim import get_preset

    return digest(dataclasses.asdict(get_preset(w["preset"], **world_overrides(w))))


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
