"""The settings of `rote demo`: the presets (``small``, ``full``: YAML files
in rote/configs/), their checks, and the world and detector configs that
they name.

A setting is part of the key of every stage that reads it
(:mod:`rote.apps.demo.runner`), so a changed value recomputes only those.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import warnings
from pathlib import Path

from rote.apps.demo.runner import digest
from rote.models.config import CONFIG_DIR, merge_chain, read_chain, read_merged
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

# The demo's presets: YAML files in rote/configs/, each a `full` with what
# it changes (`base:`, as the detector configs). `rote demo --preset FILE`
# takes a file of one's own in the same form.
DEMO_PRESETS = {"small": "demo_small.yaml", "full": "demo_full.yaml"}
REFERENCE_PRESET = "full"  # the preset that has every key
# What a world of the settings may say (docs/demo.md, "Presets").
WORLD_KEYS = (
    "preset",
    "traversals",
    "route_length",
    "split",
    "val_fraction",
    "split_gap",
    "azimuth_steps",
    "traffic_of",
)
PPSCORE_KEYS = ("mode", "radius")


def preset_path(preset) -> Path:
    """The YAML file of a demo preset: a built-in name or a path."""
    name = os.fspath(preset)
    if name in DEMO_PRESETS:
        return CONFIG_DIR / DEMO_PRESETS[name]
    if name.endswith((".yaml", ".yml")) or os.path.sep in name or os.path.exists(name):
        return Path(name)
    raise ValueError(f"unknown demo preset {name!r}; choose from {', '.join(DEMO_PRESETS)}, or give a YAML file")


def read_preset(preset) -> dict:
    """A demo preset's settings, its file merged over its bases; the keys are checked, the values not yet."""
    path = preset_path(preset)
    chain = read_chain(path, DEMO_PRESETS)
    reference = read_merged(CONFIG_DIR / DEMO_PRESETS[REFERENCE_PRESET], DEMO_PRESETS)
    for where, data in chain:
        _check_keys(data, reference, where, complete=where == chain[-1][0])
    s = merge_chain(chain)
    _check_keys(s, reference, path, complete=True)
    if path != CONFIG_DIR / DEMO_PRESETS.get(os.fspath(preset), ""):  # a file of one's own
        for key in ("config", "pvrcnn_config"):
            s[key] = _relative_to(s[key], path)
    return s


def _check_keys(data: dict, reference: dict, where, complete: bool) -> None:
    """A preset file's keys: those of the reference preset (all of them where
    `complete`), its worlds' and ppscore's the known ones."""
    unknown = sorted(set(data) - set(reference))
    if unknown:
        raise ValueError(f"{where}: unknown demo setting {unknown[0]} (settings: {', '.join(sorted(reference))})")
    missing = sorted(set(reference) - set(data))
    if complete and missing:
        raise ValueError(f"{where}: missing demo setting {missing[0]}")
    sections = {"source": WORLD_KEYS, "target": WORLD_KEYS, "source_val": WORLD_KEYS, "ppscore": PPSCORE_KEYS}
    for key, known in sections.items():
        if key not in data:
            continue
        if not isinstance(data[key], dict):
            raise ValueError(f"{where}: {key} must be a mapping, got {data[key]!r}")
        bad = sorted(set(data[key]) - set(known))
        if bad:
            raise ValueError(f"{where}: unknown key {key}.{bad[0]} (known: {', '.join(known)})")


def _relative_to(config, preset_file: Path):
    """A detector config named by a relative path in a preset file of one's own: relative to that file."""
    if not isinstance(config, str) or config in ("paper", "small") or os.path.isabs(config):
        return config
    if not config.endswith((".yaml", ".yml")) and os.path.sep not in config:
        return config  # a shipped file's name: the config loader knows it
    return str((preset_file.parent / config).resolve())


def demo_settings(preset: str = "small", **overrides) -> dict:
    """The settings of a demo preset (a built-in name or a YAML file) with
    top-level fields replaced."""
    s = read_preset(preset)
    if os.fspath(preset) not in DEMO_PRESETS:  # a file of one's own: its errors name it
        try:
            check_settings(s)
        except (ValueError, FileNotFoundError) as exc:
            raise type(exc)(f"{preset_path(preset)}: {exc}") from None
    bad = sorted(set(overrides) - set(s))
    if bad:
        raise ValueError(f"unknown demo setting(s) {', '.join(bad)}; settings: {', '.join(sorted(s))}")
    s.update(copy.deepcopy(overrides))
    s["preset"] = os.fspath(preset)
    check_settings(s)
    return s


def __getattr__(name):
    if name == "PRESETS":  # the old name of the presets, as dicts
        warnings.warn(
            "rote.apps.demo.PRESETS is deprecated: demo_settings(name) reads a preset, DEMO_PRESETS names their files",
            DeprecationWarning,
            stacklevel=2,
        )
        return {n: read_preset(n) for n in DEMO_PRESETS}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def check_settings(s: dict) -> None:
    """A ValueError naming the first setting that is not what the demo takes."""
    _check_counts(s)
    _check_runs(s)
    _check_detectors(s)
    for side in ("source", "target", "source_val"):
        _check_world(s[side], side)
    pp = s["ppscore"]
    if not isinstance(pp, dict) or pp.get("mode") not in ("map", "window", "authors", "reference"):
        raise ValueError(
            f"ppscore.mode must be map, window or authors, got {pp.get('mode') if isinstance(pp, dict) else pp!r}"
        )
    as_positive_number(pp.get("radius"), "ppscore.radius")


def _whole(value, name: str, *, low: int = 1, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value < 2**31:
        what = "a positive integer" if low == 1 else f"an integer from {low}"
        raise ValueError(f"{name} must be {what} (below 2**31), got {value!r}")


def _check_counts(s: dict) -> None:
    _whole(s["seed"], "seed", low=0)
    for name in ("rounds", "epochs_per_round", "sn_epochs"):
        _whole(s[name], name)
    for name in ("source_epochs", "in_domain_epochs", "max_source_scans", "max_target_scans", "pvrcnn_epochs"):
        _whole(s[name], name, allow_none=True)
    if s["self_training_lr"] is not None:
        as_positive_number(s["self_training_lr"], "self_training_lr")
    if s["in_domain_init"] not in ("source", "scratch"):
        raise ValueError(f"in_domain_init must be 'source' or 'scratch', got {s['in_domain_init']!r}")


def _names(value, name: str) -> list:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{name} must be a list of run names, got {value!r}")
    return value


def _check_runs(s: dict) -> None:
    unknown = [r for r in _names(s["runs"], "runs") if r not in ADAPT_RUNS]
    if unknown:
        raise ValueError(f"unknown self-training run(s) {', '.join(unknown)}; known: {', '.join(ADAPT_RUNS)}")
    if "rote-da" not in s["runs"]:
        raise ValueError("the runs must include rote-da")
    bad = [r for r in _names(s["pvrcnn_runs"], "pvrcnn_runs") if r not in PVRCNN_RUNS]
    if bad:
        raise ValueError(f"unknown PV-RCNN self-training run(s) {', '.join(bad)}; known: {', '.join(PVRCNN_RUNS)}")
    if s["pvrcnn_runs"] and "rote-da" not in s["pvrcnn_runs"]:
        raise ValueError("pvrcnn_runs must include rote-da (or be empty: no PV-RCNN rows)")


def _check_detectors(s: dict) -> None:
    """The detector configs: each loads (with the overrides) and passes its own checks."""
    for name in ("config", "pvrcnn_config"):
        if not isinstance(s[name], (str, dict)) or not s[name]:
            raise ValueError(f"{name} must name a detector config (paper, small or a YAML file), got {s[name]!r}")
    if not isinstance(s["config_overrides"], dict):
        raise ValueError(f"config_overrides must be a mapping of config keys, got {s['config_overrides']!r}")
    model_config(s)
    pvrcnn_config(s)


def _check_world(w: dict, side: str) -> None:
    from rote.sim import WORLD_PRESETS, get_preset

    for key in ("preset", "traffic_of"):
        v = w.get(key)
        if (key == "preset" or v is not None) and (not isinstance(v, str) or v not in WORLD_PRESETS):
            raise ValueError(f"{side}.{key} must be a world preset ({', '.join(WORLD_PRESETS)}), got {w.get(key)!r}")
    for key in ("traversals", "azimuth_steps"):
        _whole(w.get(key), f"{side}.{key}", allow_none=True)
    for key in ("route_length", "val_fraction", "split_gap"):
        v = w.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            raise ValueError(f"{side}.{key} must be a number, got {v!r}")
    if w.get("split", "train") not in ("train", "trainval"):
        raise ValueError(f"{side}.split must be train or trainval, got {w['split']!r}")
    try:
        get_preset(w["preset"], **world_overrides(w))  # the preset's own checks of the values
    except ValueError as exc:
        raise ValueError(f"{side}: {exc}") from None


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
