"""Detector configurations as plain YAML.

``load_config("paper")`` / ``load_config("small")`` read the files shipped in
``rote/configs/``; any other string is a path to a YAML file. A file may build
on another with a ``base:`` key and set only what it changes (docs/detectors.md,
"Your own config"):

* ``base:`` names a built-in config of the same detector (``paper``, ``small``),
  a shipped file by its name without ``.yaml`` (``pointrcnn_paper``,
  ``pvrcnn_small``), or a path, relative to the file that names it;
* the file's mappings merge into its base's key by key, recursively; a list or
  a scalar replaces the base's value, and so does a mapping keyed by class name
  (``gt_sampling.per_class``, ``min_points``), so that a config with fewer
  classes can drop the others;
* null is a value like any other: it replaces the base's. No key can be
  removed, as every key is required.

A config (the merged file, a file without ``base:``, or a dict, which is
always complete) must have exactly the keys of its detector's reference config
(the shipped ``paper`` file), each of the same kind and shape, and pass the
detector's value checks (:class:`ConfigSchema`): a misspelt, missing or
wrongly typed key is a ValueError naming it and the file that holds it.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from rote.method.fbs import OLD_FBS_PRESETS
from rote.utils.deprecation import renamed_value

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
BUILTIN = {"paper": "pointrcnn_paper.yaml", "small": "pointrcnn_small.yaml"}
FREE_MAPPINGS = ("per_class", "min_points")  # keyed by class name: any subset of model.classes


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


# --------------------------------------------------------------------------- base: and merging


def base_path(value, naming: Path, builtin: dict) -> Path:
    """The file that ``base: value`` in the file `naming` stands for: a short
    name of `builtin` (the detector's built-ins), a shipped file's name without
    ``.yaml``, else a path (relative ones from the folder of `naming`)."""
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"{naming}: base must name a built-in config or a YAML file, got {value!r}")
    if value in builtin:
        return CONFIG_DIR / builtin[value]
    shipped = CONFIG_DIR / f"{value}.yaml"
    if os.path.basename(value) == value and not value.endswith((".yaml", ".yml")) and shipped.is_file():
        return shipped
    path = Path(value).expanduser()
    return path if path.is_absolute() else naming.parent / path


def read_chain(path: Path, builtin: dict) -> list:
    """[(file, its keys)] of a YAML file and its bases, the file first and
    ``base`` taken out of each. A base that is missing or leads back to a file
    of the chain is an error naming the file that names it."""
    chain, seen = [], []
    while True:
        data = read_yaml(path)
        chain.append((path, data))
        seen.append(path.resolve())
        if "base" not in data:
            return chain
        value = data.pop("base")
        base = base_path(value, path, builtin)
        if not base.is_file():
            raise FileNotFoundError(f"{path}: its base {value!r} is not a built-in config or a file ({base})")
        if base.resolve() in seen:
            cycle = " -> ".join(str(p) for p, _ in chain[seen.index(base.resolve()) :])
            raise ValueError(f"{path}: base {value!r} makes a cycle ({cycle} -> {base})")
        path = base


def merge(base: dict, child: dict) -> dict:
    """`child` over a copy of `base`: mappings merge key by key, recursively;
    anything else, and a mapping keyed by class name, replaces the base's value.
    The keys keep the base's order, and new ones follow."""
    out = copy.deepcopy(base)
    for key, value in child.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict) and key not in FREE_MAPPINGS:
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def merge_chain(chain: list) -> dict:
    """The config of a :func:`read_chain` chain: each file over its base."""
    cfg = chain[-1][1]
    for _, data in reversed(chain[:-1]):
        cfg = merge(cfg, data)
    return cfg


def read_merged(path, builtin: dict | None = None) -> dict:
    """A YAML file merged over its bases, unchecked (`builtin`: the short names
    its bases may use)."""
    return merge_chain(read_chain(Path(path), builtin or {}))


# --------------------------------------------------------------------------- the schema check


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


def _check(value, ref, where: str, partial: bool = False) -> None:
    """`value` has the keys (all of them unless `partial`: a file that has a
    base), kinds and shapes of the reference `ref`; `where` is its key path."""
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
        if missing and not partial:
            raise ValueError(f"config: missing key {where + '.' if where else ''}{missing[0]}")
        for k in ref:
            if k in value:
                _check(value[k], ref[k], f"{where}.{k}" if where else k, partial)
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
    passes = m["roi_head"]["refine_passes"]
    if passes != int(passes) or passes < 1:
        raise ValueError(f"config: model.roi_head.refine_passes must be a whole number >= 1, got {passes}")
    scaling = d["augment"]["object_scaling"]
    if len(scaling) != 2 or not 0 < scaling[0] <= scaling[1]:
        raise ValueError(f"config: data.augment.object_scaling must be [lo, hi] with 0 < lo <= hi, got {scaling}")
    if m["point_head"]["fbs"]["preset"] not in ("paper", "authors"):
        raise ValueError("config: model.point_head.fbs.preset must be 'paper' or 'authors'")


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


# --------------------------------------------------------------------------- loading


@dataclass(frozen=True)
class ConfigSchema:
    """One detector's configs: their built-in names, the reference config whose
    keys, kinds and shapes every config must have, and the detector's checks of
    values across keys (run on a config that has the reference's shape)."""

    builtin: dict  # short name -> file in CONFIG_DIR
    check_values: Callable[[dict], None]
    reference: str = "paper"  # the built-in that is the schema
    renamed: Callable[[dict], None] | None = None  # puts values under their new names (with a warning)

    def path_of(self, name: str) -> Path:
        if name in self.builtin:
            return CONFIG_DIR / self.builtin[name]
        if name.endswith((".yaml", ".yml")) or os.path.sep in name or os.path.exists(name):
            return Path(name)
        raise ValueError(f"unknown config {name!r}: use {' or '.join(self.builtin)}, or a path to a YAML file")

    def load(self, spec) -> dict:
        """A checked config dict from a built-in name, a YAML path (merged
        over its bases) or a complete dict; errors name the file at fault."""
        reference = read_merged(CONFIG_DIR / self.builtin[self.reference], self.builtin)
        if isinstance(spec, dict):
            source, chain = "the given config", [("the given config", copy.deepcopy(spec))]
        else:
            path = self.path_of(os.fspath(spec))
            source, chain = str(path), read_chain(path, self.builtin)
        if len(chain) > 1:  # each file's own keys first, so that an error names the file that holds the key
            for where, data in chain:
                _named(where, _check, data, reference, "", True)
        cfg = merge_chain(chain)
        _named(source, _check, cfg, reference, "")
        if self.renamed:
            self.renamed(cfg)
        _named(source, self.check_values, cfg)
        return cfg


def _named(source, check, *args) -> None:
    """Run a check; its ValueError names `source`."""
    try:
        check(*args)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None


def load_validated(spec, builtin: dict, check_values) -> dict:
    """A config dict from a built-in name (a key of `builtin`), a YAML path
    or a dict, checked against the built-in ``paper`` config and then by
    `check_values` (:meth:`ConfigSchema.load`)."""
    return ConfigSchema(builtin, check_values).load(spec)


def _renamed_values(cfg: dict) -> None:
    """Old names of PointRCNN config values: FB-S's preset ``reference`` is ``authors``."""
    fbs = cfg["model"]["point_head"]["fbs"]
    fbs["preset"] = renamed_value(fbs["preset"], OLD_FBS_PRESETS, "config: model.point_head.fbs.preset")


POINTRCNN_SCHEMA = ConfigSchema(BUILTIN, _check_values, renamed=_renamed_values)


def load_config(spec="small") -> dict:
    """A validated PointRCNN config dict from a built-in name, a YAML path or a dict."""
    return POINTRCNN_SCHEMA.load(spec)
