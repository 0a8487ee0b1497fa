"""Detector configurations as plain YAML.

``load_config("paper")`` / ``load_config("small")`` read the files shipped in
``rote/configs/``; any other string is a path to a YAML file (copy one of the
shipped files and edit it). A config must have exactly the keys of the
shipped ``paper`` config, which serves as the schema: a misspelt, missing or
wrongly typed key is a ValueError naming it.
"""

from __future__ import annotations

import copy
import math
import os
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
BUILTIN = {"paper": "pointrcnn_paper.yaml", "small": "pointrcnn_small.yaml"}


def read_yaml(path: Path) -> dict:
    import yaml

    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file (byte {exc.start} is not UTF-8)") from None
    except (yaml.YAMLError, ValueError) as exc:  # ValueError: e.g. a date such as 2024-13-01
        raise ValueError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a config is a mapping of sections, got {type(data).__name__}")
    return data


def _kind(value) -> str:
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, (int, float)):
        return "number"
    if isinstance(value, str):
        return "str"
    if isinstance(value, list):
        return "list"
    if isinstance(value, dict):
        return "mapping"
    if value is None:
        return "null"
    return type(value).__name__


FREE_MAPPINGS = ("per_class", "min_points")  # keyed by class name: any subset of model.classes


def _check(value, ref, where: str) -> None:
    if where.rsplit(".", 1)[-1] in FREE_MAPPINGS:
        if not isinstance(value, dict) or any(_kind(v) != "number" for v in value.values()):
            raise ValueError(f"config: {where} must map class names to numbers")
        for name, count in value.items():
            _check_number(count, 0, f"{where}.{name}")  # counts of boxes or points
        return
    if isinstance(ref, dict):
        if not isinstance(value, dict):
            raise ValueError(f"config: {where} must be a mapping, got {_kind(value)}")
        unknown = sorted(set(value) - set(ref))
        if unknown:
            raise ValueError(
                f"config: unknown key {where + '.' if where else ''}{unknown[0]} (known here: {', '.join(sorted(ref))})"
            )
        missing = sorted(set(ref) - set(value))
        if missing:
            raise ValueError(f"config: missing key {where + '.' if where else ''}{missing[0]}")
        for k in ref:
            _check(value[k], ref[k], f"{where}.{k}" if where else k)
    elif isinstance(ref, list):
        if not isinstance(value, list):
            raise ValueError(f"config: {where} must be a list, got {_kind(value)}")
        if ref and isinstance(ref[0], dict):
            for i, item in enumerate(value):
                _check(item, ref[0], f"{where}[{i}]")
        else:
            _check_list(value, ref, where)
    elif ref is None or value is None:
        # Keys whose reference is null (a global set abstraction's npoint) take null or a number.
        if value is not None and _kind(value) != "number":
            raise ValueError(f"config: {where} must be a number or null, got {_kind(value)}")
        if value is None and ref is not None and not where.endswith("npoint"):
            raise ValueError(f"config: {where} must not be null")
    elif _kind(value) != _kind(ref):
        raise ValueError(f"config: {where} must be a {_kind(ref)}, got {_kind(value)} ({value!r})")
    elif _kind(value) == "number":
        _check_number(value, ref, where)


def _leaves(value, depth=0):
    """(depth, value) of every non-list item of nested lists."""
    for item in value:
        if isinstance(item, list):
            yield from _leaves(item, depth + 1)
        else:
            yield depth, item


def _check_list(value: list, ref: list, where: str) -> None:
    """A list of numbers or names (nested or not) like the shipped one: the
    same nesting and kinds of items, numbers finite, whole where it has whole numbers."""
    shape = {(d, _kind(v)) for d, v in _leaves(ref)}
    whole = bool(shape) and all(isinstance(v, int) and not isinstance(v, bool) for _, v in _leaves(ref))
    for d, v in _leaves(value):
        if shape and (d, _kind(v)) not in shape:
            want = " or ".join(sorted({k for _, k in shape}))
            raise ValueError(f"config: {where} must be a list like {ref!r} ({want} items), got {value!r}")
        if _kind(v) == "number":
            _check_number(v, 0 if whole else 0.0, where)


def _check_number(value, ref, where: str) -> None:
    """Finite, and whole where the shipped config has a whole number (counts, sizes, seeds)."""
    if not math.isfinite(value):
        raise ValueError(f"config: {where} must be a finite number, got {value!r}")
    if isinstance(ref, int) and not isinstance(value, int):
        raise ValueError(f"config: {where} must be a whole number, got {value!r}")
    if isinstance(value, int) and abs(value) >= 2**31:  # sizes and counts go to torch and the C++ core
        raise ValueError(f"config: {where} must be below 2**31, got {value!r}")


def _check_values(cfg: dict) -> None:
    m, d, t = cfg["model"], cfg["data"], cfg["train"]
    if not m["classes"]:
        raise ValueError("config: model.classes is empty")
    if len(m["mean_sizes"]) != len(m["classes"]) or any(len(s) != 3 or min(s) <= 0 for s in m["mean_sizes"]):
        raise ValueError("config: model.mean_sizes needs one positive [dx, dy, dz] per class of model.classes")
    for i, level in enumerate(m["backbone"]["sa"]):
        n = len(level["radii"])
        if n == 0 or len(level["nsamples"]) != n or len(level["mlps"]) != n:
            raise ValueError(f"config: model.backbone.sa[{i}] needs as many radii, nsamples and mlps (>= 1)")
    if len(m["backbone"]["fp"]) != len(m["backbone"]["sa"]):
        raise ValueError("config: model.backbone.fp needs one MLP per set abstraction level")
    if d["num_points"] < 1 or t["batch_size"] < 1 or t["epochs"] < 1:
        raise ValueError("config: data.num_points, train.batch_size and train.epochs must be positive")
    if len(d["point_range"]) != 6:
        raise ValueError("config: data.point_range is [xmin, ymin, zmin, xmax, ymax, zmax]")
    for key in FREE_MAPPINGS:
        unknown = sorted(set(d["augment"]["gt_sampling"][key]) - set(m["classes"]))
        if unknown:
            raise ValueError(
                f"config: data.augment.gt_sampling.{key} names unknown class {unknown[0]!r} "
                f"(model.classes: {', '.join(m['classes'])})"
            )
    from rote.models.box_coding import HEADING_CODES

    if m["point_head"]["heading_code"] not in HEADING_CODES:
        raise ValueError(f"config: model.point_head.heading_code must be one of {', '.join(HEADING_CODES)}")
    from rote.models.roi_head import SIZE_ANCHORS

    if m["roi_head"]["size_anchor"] not in SIZE_ANCHORS:
        raise ValueError(f"config: model.roi_head.size_anchor must be one of {', '.join(SIZE_ANCHORS)}")
    _check_roi_size_learning(m["roi_head"])
    scaling = d["augment"]["object_scaling"]
    if len(scaling) != 2 or not 0 < scaling[0] <= scaling[1]:
        raise ValueError(f"config: data.augment.object_scaling must be [lo, hi] with 0 < lo <= hi, got {scaling}")
    if m["point_head"]["fbs"]["preset"] not in ("paper", "reference"):
        raise ValueError("config: model.point_head.fbs.preset must be 'paper' or 'reference'")


def _check_roi_size_learning(roi: dict) -> None:
    aug, bins = roi["size_augment"], roi["extent_bins"]
    if aug and (
        len(aug) != 3
        or any(
            not isinstance(r, list)
            or len(r) != 2
            or _kind(r[0]) != "number"
            or _kind(r[1]) != "number"
            or not 0 < r[0] <= r[1]
            for r in aug
        )
    ):
        raise ValueError(
            f"config: model.roi_head.size_augment must be [] or three [lo, hi] with 0 < lo <= hi (x, y, z), got {aug}"
        )
    if bins and (
        len(bins) != 3
        or any(
            not isinstance(b, list)
            or len(b) != 3
            or any(_kind(v) != "number" for v in b)
            or not b[0] < b[1]
            or b[2] != int(b[2])
            or b[2] < 1
            for b in bins
        )
    ):
        raise ValueError(
            f"config: model.roi_head.extent_bins must be [] or three [lo, hi, bins] with lo < hi and "
            f"a positive whole number of bins (x, y, z), got {bins}"
        )


def load_validated(spec, builtin: dict, check_values) -> dict:
    """A config dict from a built-in name (a key of `builtin`), a YAML path
    or a dict, checked key by key against the built-in ``paper`` config and
    then by `check_values`; errors name the source."""
    reference = read_yaml(CONFIG_DIR / builtin["paper"])
    if isinstance(spec, dict):
        cfg = copy.deepcopy(spec)
        source = "the given config"
    else:
        name = os.fspath(spec)
        if name in builtin:
            path = CONFIG_DIR / builtin[name]
        elif name.endswith((".yaml", ".yml")) or os.path.sep in name or os.path.exists(name):
            path = Path(name)
        else:
            raise ValueError(f"unknown config {name!r}: use {' or '.join(builtin)}, or a path to a YAML file")
        cfg = read_yaml(path)
        source = str(path)
    try:
        _check(cfg, reference, "")
        check_values(cfg)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    return cfg


def load_config(spec="small") -> dict:
    """A validated config dict from a built-in name, a YAML path or a dict."""
    return load_validated(spec, BUILTIN, _check_values)
