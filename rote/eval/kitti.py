"""KITTI-metric AP (docs/method.md §6.1) and its depth-range breakdown (docs/method.md §6.2).

>>> from rote.eval import kitti
>>> res = kitti.evaluate(gt_annos, dt_annos)                # easy / moderate / hard
>>> res.ap("3d", "Car", "moderate", recall_points=40, overlap="strict")
>>> res = kitti.evaluate_by_range(gt_annos, dt_annos)       # 0-30, 30-50, 50-80, 0-80 m
>>> print(res.table())

Per-scan annotation dicts use the KITTI label layout: ``name``, ``truncated``,
``occluded``, ``alpha``, ``bbox`` (x1 y1 x2 y2), ``dimensions`` (l h w),
``location`` (camera x y z of the bottom centre), ``rotation_y`` and, for
detections, ``score``. Values are AP in percent.

Overlap matrices are computed once per metric for all scans in one C++ call
(double precision, recentred, robust clipping); the per-threshold matching
runs in C++ with OpenMP over scans. An AP whose class has no valid ground
truth in the evaluated set is 0, as in the KITTI devkit and its Python ports;
``num_gt`` tells such cells apart.
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from rote import _core
from rote.eval._annos import Batch, check_pair, collect
from rote.utils.checks import as_threads

__all__ = ["evaluate", "evaluate_by_range", "KittiResult", "RangeResult", "OVERLAPS", "DIFFICULTIES", "CLASSES"]

# Canonical spelling of the classes the KITTI evaluators know.
CLASSES = {
    "car": "Car",
    "pedestrian": "Pedestrian",
    "cyclist": "Cyclist",
    "van": "Van",
    "person_sitting": "Person_sitting",
    "truck": "Truck",
}
# Ground truth of the neighbour class is ignored (neither TP nor FN).
NEIGHBOURS = {"car": "van", "pedestrian": "person_sitting"}
# Minimum overlaps per set, metric and class (the devkit's two sets).
_STRICT = {"car": 0.7, "pedestrian": 0.5, "cyclist": 0.5, "van": 0.7, "person_sitting": 0.5, "truck": 0.7}
_LOOSE_2D = {"car": 0.7, "pedestrian": 0.5, "cyclist": 0.5, "van": 0.7, "person_sitting": 0.5, "truck": 0.5}
_LOOSE_3D = {"car": 0.5, "pedestrian": 0.25, "cyclist": 0.25, "van": 0.5, "person_sitting": 0.25, "truck": 0.5}
OVERLAPS = {
    "strict": {"bbox": _STRICT, "aos": _STRICT, "bev": _STRICT, "3d": _STRICT},
    "loose": {"bbox": _LOOSE_2D, "aos": _LOOSE_2D, "bev": _LOOSE_3D, "3d": _LOOSE_3D},
}
# difficulty -> (min bbox height px, max occlusion, max truncation)
DIFFICULTIES = {"easy": (40.0, 0, 0.15), "moderate": (25.0, 1, 0.30), "hard": (25.0, 2, 0.50)}
METRICS = ("bbox", "bev", "3d", "aos")
_METRIC_LABELS = {"bbox": "AP_2D", "bev": "AP_BEV", "3d": "AP_3D", "aos": "AOS"}
_NUM_SAMPLE_PTS = 41


# ------------------------------------------------------------------ helpers


def _canon_classes(classes) -> list[str]:
    if isinstance(classes, str):
        classes = (classes,)
    try:
        items = list(classes)
    except TypeError:
        raise ValueError(f"classes must be a sequence of class names, got {classes!r}") from None
    if not items:
        raise ValueError("classes is empty")
    out = []
    for c in items:
        key = str(c).lower()
        if key not in CLASSES:
            raise ValueError(f"unknown class {c!r}; the KITTI metric knows {', '.join(CLASSES.values())}")
        if key not in out:
            out.append(key)
    return out


def _class_key(cls) -> str:
    key = str(cls).lower()
    if key not in CLASSES:
        raise ValueError(f"unknown class {cls!r}; the KITTI metric knows {', '.join(CLASSES.values())}")
    return key


def _check_choice(value, allowed, what):
    if value not in allowed:
        raise ValueError(f"{what} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
    return value


def _curve_to_ap(curve: dict) -> dict:
    """Precision/recall (and AOS) envelopes and AP from a C++ curve."""
    tp = curve["tp"].astype(np.float64)
    fp = curve["fp"].astype(np.float64)
    fn = curve["fn"].astype(np.float64)
    T = len(tp)
    n = max(_NUM_SAMPLE_PTS, T)
    prec, rec, aos = np.zeros(n), np.zeros(n), np.zeros(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        # 0/0 (every detection at this threshold absorbed by ignored boxes) counts as 0.
        prec[:T] = np.where(tp + fp > 0, tp / (tp + fp), 0.0)
        rec[:T] = np.where(tp + fn > 0, tp / (tp + fn), 0.0)
        aos[:T] = np.where(tp + fp > 0, curve["similarity"] / (tp + fp), 0.0)
    # Envelope: the best precision at this or any higher recall.
    prec, rec, aos = (np.maximum.accumulate(x[::-1])[::-1] for x in (prec, rec, aos))
    out = {
        "num_gt": int(curve["num_valid_gt"]),
        "precision": prec[:_NUM_SAMPLE_PTS],
        "recall": rec[:_NUM_SAMPLE_PTS],
        "aos": aos[:_NUM_SAMPLE_PTS],
        "thresholds": curve["thresholds"],
        "tp": curve["tp"],
        "fp": curve["fp"],
        "fn": curve["fn"],
    }
    for name, p in (("ap", prec), ("aos_ap", aos)):
        out[name] = {11: float(p[0:41:4].sum() / 11 * 100), 40: float(p[1:41].sum() / 40 * 100)}
    return out


class _Inputs:
    """Validated, concatenated annotations and their overlap matrices."""

    def __init__(self, gt_annos, dt_annos, gt_fields, dt_fields, metrics, num_threads):
        t0 = time.perf_counter()
        check_pair(gt_annos, dt_annos)
        self.gt: Batch = collect(gt_annos, "gt_annos", gt_fields)
        self.dt: Batch = collect(dt_annos, "dt_annos", dt_fields)
        self.threads = as_threads(num_threads)
        self.overlaps = {}
        gc, dc = self.gt.counts, self.dt.counts
        t1 = time.perf_counter()
        if "bbox" in metrics or "aos" in metrics:
            iou, over = _core.eval_image_box_overlaps(self.gt["bbox"], self.dt["bbox"], gc, dc, self.threads)
            self.overlaps["bbox"] = iou
            self.dontcare_overlaps = over
            self.gt_is_dontcare = (self.gt.names == "dontcare").astype(np.uint8)
        want_bev, want_3d = "bev" in metrics, "3d" in metrics
        if want_bev or want_3d:
            gbox = np.column_stack([self.gt["location"], self.gt["dimensions"], self.gt["rotation_y"]])
            dbox = np.column_stack([self.dt["location"], self.dt["dimensions"], self.dt["rotation_y"]])
            bev, d3 = _core.eval_camera_box_overlaps(gbox, dbox, gc, dc, want_bev, want_3d, self.threads)
            if want_bev:
                self.overlaps["bev"] = bev
            if want_3d:
                self.overlaps["3d"] = d3
        self._cache = {}
        # Seconds spent per stage (reported by benchmarks/bench_eval.py).
        self.timings = {"validate": t1 - t0, "overlaps": time.perf_counter() - t1, "matching": 0.0}

    def curve(self, metric: str, gt_status, dt_status, min_overlap: float, key) -> dict:
        """AP data for one metric and status assignment, cached by ``key``."""
        base = "bbox" if metric == "aos" else metric  # AOS comes with the 2D matching
        full_key = (base, min_overlap) + tuple(key)
        if full_key not in self._cache:
            t0 = time.perf_counter()
            kwargs = {}
            if base == "bbox":
                kwargs = dict(gt_alpha=self.gt["alpha"], dt_alpha=self.dt["alpha"]) if "alpha" in self.gt.fields else {}
                kwargs.update(dontcare_overlaps=self.dontcare_overlaps, gt_is_dontcare=self.gt_is_dontcare)
            raw = _core.eval_kitti_curve(
                self.overlaps[base],
                self.gt.counts,
                self.dt.counts,
                gt_status,
                dt_status,
                self.dt["score"],
                float(min_overlap),
                num_sample_pts=_NUM_SAMPLE_PTS,
                num_threads=self.threads,
                **kwargs,
            )
            self._cache[full_key] = _curve_to_ap(raw)
            self.timings["matching"] += time.perf_counter() - t0
        return self._cache[full_key]


def _statuses(names_gt, names_dt, cls):
    match_gt = names_gt == cls
    neighbour = names_gt == NEIGHBOURS[cls] if cls in NEIGHBOURS else np.zeros(len(names_gt), bool)
    return match_gt, neighbour, names_dt == cls


def _difficulty_status(inp: _Inputs, cls: str, difficulty: str):
    min_h, max_occ, max_trunc = DIFFICULTIES[difficulty]
    gt, dt = inp.gt, inp.dt
    match_gt, neighbour, match_dt = _statuses(gt.names, dt.names, cls)
    height = gt["bbox"][:, 3] - gt["bbox"][:, 1]
    too_hard = (gt["occluded"] > max_occ) | (gt["truncated"] > max_trunc) | (height <= min_h)
    gs = np.full(len(gt), -1, np.int8)
    gs[neighbour | (match_gt & too_hard)] = 1
    gs[match_gt & ~too_hard] = 0
    dheight = np.abs(dt["bbox"][:, 3] - dt["bbox"][:, 1])
    ds = np.full(len(dt), -1, np.int8)
    ds[match_dt] = 0
    ds[dheight < min_h] = 1  # checked first, whatever the class
    return gs, ds


def _range_status(inp: _Inputs, cls: str, lo: float, hi: float, convention: str):
    gt, dt = inp.gt, inp.dt
    match_gt, neighbour, match_dt = _statuses(gt.names, dt.names, cls)
    zg, zd = gt["location"][:, 2], dt["location"][:, 2]
    gs = np.full(len(gt), -1, np.int8)
    ds = np.full(len(dt), -1, np.int8)
    if convention == "remove":
        # Boxes outside (lo, hi] are dropped (same as "not considered").
        in_g, in_d = (zg > lo) & (zg <= hi), (zd > lo) & (zd <= hi)
        gs[neighbour & in_g] = 1
        gs[match_gt & in_g] = 0
        ds[match_dt & in_d] = 0
    else:
        # Out-of-range boxes of the class are ignored, as are hard ones.
        in_g, in_d = (zg > lo) & (zg < hi), (zd > lo) & (zd < hi)
        hard = (gt["occluded"] > 2) | (gt["truncated"] > 0.5)
        gs[neighbour | match_gt] = 1
        gs[match_gt & in_g & ~hard] = 0
        ds[match_dt] = 1
        ds[match_dt & in_d] = 0
    return gs, ds


def _fmt(value: float, digits: int) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def render_table(title, classes, names, groups, rows, fmt, digits, label="Metric"):
    """A classes x groups table; ``classes`` are the keys of the row dicts,
    ``names`` their display names; rows = [(label, {(cls, group): value})]."""
    _check_choice(fmt, ("text", "markdown", "latex"), "fmt")
    cells = [[_fmt(vals[(c, g)], digits) for c in classes for g in groups] for _, vals in rows]
    if fmt == "latex":
        spec = "@{}l" + "l".join("c" * len(groups) for _ in classes) + "@{}"
        head = " & " + " &  & ".join(rf"\multicolumn{{{len(groups)}}}{{c}}{{{n}}}" for n in names) + r" \\"
        rules, col = [], 2
        for _ in classes:
            rules.append(rf"\cmidrule(lr){{{col}-{col + len(groups) - 1}}}")
            col += len(groups) + 1
        sub = label + " & " + " &  & ".join(" & ".join(groups) for _ in classes) + r" \\ \midrule"
        body = []
        for (name, _), row in zip(rows, cells):
            parts = [" & ".join(row[i * len(groups) : (i + 1) * len(groups)]) for i in range(len(classes))]
            body.append(name.replace("_", r"\_") + " & " + " &  & ".join(parts) + r" \\")
        lines = [f"% {title}", rf"\begin{{tabular}}{{{spec}}}", r"\toprule", head, " ".join(rules), sub]
        return "\n".join(lines + body + [r"\bottomrule", r"\end{tabular}"])
    if fmt == "markdown":
        header = "| " + label + " | " + " | ".join(f"{n} {g}" for n in names for g in groups) + " |"
        sep = "|---" + "|---:" * (len(classes) * len(groups)) + "|"
        body = ["| " + name + " | " + " | ".join(row) + " |" for (name, _), row in zip(rows, cells)]
        return "\n".join([f"**{title}**", "", header, sep] + body)
    lw = max([len(label)] + [len(name) for name, _ in rows])
    cw = max([len(g) for g in groups] + [len(x) for row in cells for x in row] + [4])
    block = len(groups) * (cw + 1) - 1
    block = max(block, max(len(n) for n in names))
    cw = max(cw, (block + 1) // len(groups) - 1)
    block = len(groups) * (cw + 1) - 1

    def line(first, parts):
        return first.ljust(lw) + "   " + "   ".join(parts)

    out = [
        title,
        line("", [n.center(block) for n in names]),
        line(label, [" ".join(g.rjust(cw) for g in groups) for _ in classes]),
    ]
    for (name, _), row in zip(rows, cells):
        out.append(
            line(
                name,
                [
                    " ".join(x.rjust(cw) for x in row[i * len(groups) : (i + 1) * len(groups)])
                    for i in range(len(classes))
                ],
            )
        )
    return "\n".join(out)


def _json_number(x):
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else x


class _Result:
    """AP of every (metric, class, group, overlap set): groups are difficulty
    levels or depth ranges."""

    _groups_field = "groups"

    def __init__(self, classes, groups, metrics, data, title):
        self.classes = [CLASSES[c] for c in classes]
        self._classes = list(classes)
        self.groups = list(groups)
        self.metrics = tuple(metrics)
        self._data = data  # (metric, cls, group, overlap) -> _curve_to_ap dict
        self._title = title

    def _group_key(self, group):
        raise NotImplementedError

    def _entry(self, metric, cls, group, overlap):
        _check_choice(metric, self.metrics, "metric")
        _check_choice(overlap, ("strict", "loose"), "overlap")
        key = _class_key(cls)
        if key not in self._classes:
            raise ValueError(f"class {cls!r} was not evaluated (evaluated: {', '.join(self.classes)})")
        return self._data[(metric, key, self._group_key(group), overlap)]

    def _ap(self, metric, cls, group, recall_points, overlap):
        if recall_points not in (11, 40):
            raise ValueError(f"recall_points must be 11 or 40, got {recall_points!r}")
        e = self._entry(metric, cls, group, overlap)
        return e["aos_ap" if metric == "aos" else "ap"][recall_points]

    def num_gt(self, cls, group, *, metric=None) -> int:
        """Number of valid ground truths (those that count toward recall)."""
        return self._entry(metric or self.metrics[0], cls, group, "strict")["num_gt"]

    def curve(self, metric, cls, group, *, overlap="strict") -> dict:
        """Precision/recall envelopes at the 41 sample points, the score
        thresholds and the raw TP/FP/FN counts per threshold."""
        e = self._entry(metric, cls, group, overlap)
        keys = ("precision", "recall", "thresholds", "tp", "fp", "fn", "num_gt")
        out = {k: e[k] for k in keys}
        if metric == "aos":
            out["precision"] = e["aos"]
        return out

    def to_dict(self) -> dict:
        """JSON-ready nested dict: ap[R11|R40][strict|loose][metric][class][group]."""
        ap = {}
        for rp in (11, 40):
            for ov in ("strict", "loose"):
                for m in self.metrics:
                    for c, cname in zip(self._classes, self.classes):
                        for g in self.groups:
                            ap.setdefault(f"R{rp}", {}).setdefault(ov, {}).setdefault(m, {}).setdefault(cname, {})[
                                g
                            ] = _json_number(self._ap(m, c, g, rp, ov))
        num_gt = {cname: {g: self.num_gt(c, g) for g in self.groups} for c, cname in zip(self._classes, self.classes)}
        thresholds = {
            ov: {m: {cname: OVERLAPS[ov][m][c] for c, cname in zip(self._classes, self.classes)} for m in self.metrics}
            for ov in ("strict", "loose")
        }
        return {
            "metric": "kitti",
            self._groups_field: self.groups,
            "classes": self.classes,
            "ap": ap,
            "num_gt": num_gt,
            "min_overlaps": thresholds,
            **self._extra_dict(),
        }

    def _extra_dict(self):
        return {}

    def to_json(self, **kwargs) -> str:
        return json.dumps(self.to_dict(), **kwargs)

    def table(self, *, recall_points=(40,), overlap=("strict", "loose"), metrics=None, fmt="text", digits=1) -> str:
        """A text table laid out like the paper's Table 1: classes x groups
        columns, one row per metric / overlap set / recall points.
        ``fmt``: "text", "markdown" or "latex" (booktabs)."""
        rps = (recall_points,) if isinstance(recall_points, int) else tuple(recall_points)
        ovs = (overlap,) if isinstance(overlap, str) else tuple(overlap)
        ms = self.metrics if metrics is None else ((metrics,) if isinstance(metrics, str) else tuple(metrics))
        for rp in rps:
            if rp not in (11, 40):
                raise ValueError(f"recall_points must be 11 or 40, got {rp!r}")
        rows = []
        for rp in rps:
            for ov in ovs:
                _check_choice(ov, ("strict", "loose"), "overlap")
                for m in ms:
                    _check_choice(m, self.metrics, "metric")
                    ious = "/".join(f"{OVERLAPS[ov][m][c]:g}" for c in self._classes)
                    label = f"{_METRIC_LABELS[m]} R{rp} {ov} @{ious}"
                    vals = {(c, g): self._ap(m, c, g, rp, ov) for c in self._classes for g in self.groups}
                    rows.append((label, vals))
        return render_table(self._title, self._classes, self.classes, self.groups, rows, fmt, digits)

    def __str__(self) -> str:
        return self.table()


class KittiResult(_Result):
    """Result of :func:`evaluate`: AP per metric, class, difficulty, overlap set."""

    _groups_field = "difficulties"

    def _group_key(self, group):
        return _check_choice(group, tuple(DIFFICULTIES), "difficulty")

    def ap(self, metric, cls, difficulty, *, recall_points=40, overlap="strict") -> float:
        """AP in percent; ``metric`` in bbox/bev/3d/aos, ``difficulty`` in
        easy/moderate/hard, ``overlap`` strict or loose, ``recall_points`` 11 or 40."""
        return self._ap(metric, cls, difficulty, recall_points, overlap)


class RangeResult(_Result):
    """Result of :func:`evaluate_by_range`: AP per metric, class, depth range, overlap set."""

    _groups_field = "ranges"

    def __init__(self, classes, ranges, metrics, data, title, convention):
        self.ranges = [tuple(r) for r in ranges]
        self.convention = convention
        super().__init__(classes, [range_label(r) for r in ranges], metrics, data, title)

    def _group_key(self, group):
        if isinstance(group, str):
            label = group
        else:
            try:
                lo, hi = group
                label = range_label((float(lo), float(hi)))
            except (TypeError, ValueError):
                raise ValueError(f"range must be a (lo, hi) pair or a label like '0-30', got {group!r}") from None
        if label not in self.groups:
            raise ValueError(f"range {group!r} was not evaluated (evaluated: {', '.join(self.groups)})")
        return label

    def ap(self, metric, cls, range, *, recall_points=40, overlap="strict") -> float:  # noqa: A002 (pinned name)
        """AP in percent; ``metric`` bev or 3d, ``range`` a (lo, hi) pair or a
        label such as "0-30"."""
        return self._ap(metric, cls, range, recall_points, overlap)

    def _extra_dict(self):
        return {"convention": self.convention, "range_bounds": [list(r) for r in self.ranges]}


def range_label(r) -> str:
    lo, hi = r
    return f"{lo:g}-{hi:g}"


def as_ranges(ranges):
    try:
        out = [(float(lo), float(hi)) for lo, hi in ranges]
    except (TypeError, ValueError):
        raise ValueError(f"ranges must be a sequence of (lo, hi) pairs, got {ranges!r}") from None
    if not out:
        raise ValueError("ranges is empty")
    for lo, hi in out:
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"each range needs finite lo < hi, got ({lo:g}, {hi:g})")
    labels = [range_label(r) for r in out]
    if len(set(labels)) != len(labels):
        raise ValueError(f"ranges has duplicates: {labels}")
    return out


def _as_metrics(metrics, allowed):
    ms = (metrics,) if isinstance(metrics, str) else tuple(metrics)
    if not ms:
        raise ValueError("metrics is empty")
    for m in ms:
        _check_choice(m, allowed, "metric")
    return tuple(dict.fromkeys(ms))


# --------------------------------------------------------------------- API


def evaluate(
    gt_annos, dt_annos, classes=("Car", "Pedestrian", "Cyclist"), *, metrics=METRICS, num_threads: int | None = None
) -> KittiResult:
    """KITTI-metric AP by difficulty (easy, moderate, hard) for both overlap
    sets and 11 / 40 recall points.

    ``gt_annos`` / ``dt_annos``: one annotation dict per scan, same order.
    ``metrics``: any of "bbox", "bev", "3d", "aos" (AOS uses the 2D boxes and
    needs ``alpha``). Raises ValueError for unknown classes, missing fields,
    wrong shapes or non-finite values.
    """
    cls_keys = _canon_classes(classes)
    ms = _as_metrics(metrics, METRICS)
    gt_fields = ["bbox", "truncated", "occluded"]
    dt_fields = ["bbox", "score"]
    if "aos" in ms:
        gt_fields.append("alpha")
        dt_fields.append("alpha")
    if "bev" in ms or "3d" in ms:
        gt_fields += ["location", "dimensions", "rotation_y"]
        dt_fields += ["location", "dimensions", "rotation_y"]
    inp = _Inputs(gt_annos, dt_annos, gt_fields, dt_fields, ms, num_threads)
    data = {}
    for c in cls_keys:
        for d in DIFFICULTIES:
            gs, ds = _difficulty_status(inp, c, d)
            for m in ms:
                for ov in ("strict", "loose"):
                    data[(m, c, d, ov)] = inp.curve(m, gs, ds, OVERLAPS[ov][m][c], ("difficulty", c, d))
    title = "KITTI-metric AP (%), easy / moderate / hard"
    result = KittiResult(cls_keys, list(DIFFICULTIES), ms, data, title)
    result.timings = inp.timings
    return result


def evaluate_by_range(
    gt_annos,
    dt_annos,
    classes=("Car", "Pedestrian", "Cyclist"),
    ranges=((0, 30), (30, 50), (50, 80), (0, 80)),
    convention="remove",
    *,
    metrics=("bev", "3d"),
    num_threads: int | None = None,
) -> RangeResult:
    """KITTI-metric AP (BEV and 3D) broken down by depth (camera z of the box).

    ``convention="remove"`` (the Rote-DA paper's tables): a box belongs to a
    range if lo < z <= hi; ground truth and detections outside are removed;
    no difficulty filter. ``convention="ignore"`` (Wang et al. 2020): lo < z
    < hi; out-of-range ground truth and detections of the class are ignored
    instead (neither score nor penalise); ground truth with occlusion > 2 or
    truncation > 0.5 is ignored; no bbox-height criterion. Neither needs the
    2D ``bbox`` field.
    """
    _check_choice(convention, ("remove", "ignore"), "convention")
    cls_keys = _canon_classes(classes)
    rs = as_ranges(ranges)
    ms = _as_metrics(metrics, ("bev", "3d"))
    gt_fields = ["location", "dimensions", "rotation_y"] + (["truncated", "occluded"] if convention == "ignore" else [])
    dt_fields = ["location", "dimensions", "rotation_y", "score"]
    inp = _Inputs(gt_annos, dt_annos, gt_fields, dt_fields, ms, num_threads)
    data = {}
    for c in cls_keys:
        for r in rs:
            gs, ds = _range_status(inp, c, r[0], r[1], convention)
            for m in ms:
                for ov in ("strict", "loose"):
                    data[(m, c, range_label(r), ov)] = inp.curve(m, gs, ds, OVERLAPS[ov][m][c], ("range", c, r))
    title = f"KITTI-metric AP (%) by depth range (m), convention '{convention}'"
    result = RangeResult(cls_keys, rs, ms, data, title, convention)
    result.timings = inp.timings
    return result
