"""The report of `rote demo`: ``OUT/report.md`` with the paper's tables for
the built-in worlds, ``OUT/report.json`` with every number, and the figures
in ``OUT/figures/``. Reads only the stage folders of :mod:`rote.apps.demo`.

AP values are KITTI-metric AP in percent, 40 recall points, depth ranges by
the Rote-DA convention (docs/method.md §6.2); "strict" is IoU 0.7 / 0.5 / 0.5 (Car /
Pedestrian / Cyclist), "loose" 0.5 / 0.25 / 0.25.
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

from rote.utils.atomic import atomic_open, atomic_write_text

CLASSES = ("Car", "Pedestrian", "Cyclist")
RANGES = ("0-30", "30-50", "50-80", "0-80")
# Table 1 rows: (label, stage).
TABLE1 = (
    ("No Adaptation", "no_adaptation"),
    ("In Domain", "in_domain"),
    ("SN", "sn"),
    ("Vanilla ST", "adapt-vanilla"),
    ("ST3D", "adapt-st3d"),
    ("Rote-DA", "adapt-rote-da"),
)
# PV-RCNN rows of Table 1, when the demo ran them (`pvrcnn_runs`).
TABLE1_PVRCNN = (
    ("PV-RCNN No Adaptation", "pvrcnn_no_adaptation"),
    ("PV-RCNN Vanilla ST", "pvrcnn_adapt-vanilla"),
    ("PV-RCNN ST3D", "pvrcnn_adapt-st3d"),
    ("PV-RCNN Rote-DA (PO-F + FB-F)", "pvrcnn_adapt-rote-da"),
)
# Table 3 rows: (PO-F, FB-F, FB-S, stage); no component = vanilla self-training.
ABLATION = (
    (False, False, False, "adapt-vanilla"),
    (True, False, False, "adapt-pof"),
    (False, True, True, "adapt-fbf_fbs"),
    (True, False, True, "adapt-pof_fbs"),
    (True, True, False, "adapt-pof_fbf"),
    (True, True, True, "adapt-rote-da"),
)
RUN_LABELS = {
    "rote-da": "Rote-DA",
    "vanilla": "Vanilla ST",
    "st3d": "ST3D",
    "pof": "PO-F",
    "fbf_fbs": "FB-F + FB-S",
    "pof_fbs": "PO-F + FB-S",
    "pof_fbf": "PO-F + FB-F",
}
STRICT_BEV = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
# The size diagnostic's tables: (the demo's size.json key, title).
SIZE_ROWS = (
    ("source_val", "The source model, held-out source-domain world"),
    ("no_adaptation", "No Adaptation (the source model), target val"),
    ("in_domain", "In Domain, target val"),
    ("adapt-rote-da", "Rote-DA, last round, target val"),
)
# The targets' intervals: bootstrap resamples, and scans per block (8 scans,
# about 40 m of driving: the scans that see the same objects are drawn together).
BOOTSTRAP_N = 1000
BOOTSTRAP_BLOCK = 8


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format="png", dpi=110)
    _plt().close(fig)
    return path


# --------------------------------------------------------------------------- reading the stages


def _rounds(folder: Path) -> list[dict]:
    """round.json of every finished round of an adapt stage, in order."""
    recs = []
    for p in sorted((folder / "run").glob("round_*/round.json")):
        recs.append(json.loads(p.read_text()))
    return recs


def _evaluated_rounds(folder: Path) -> list[dict]:
    """The rounds of an adapt stage that were evaluated (every one unless it ran with eval_rounds="last")."""
    return [r for r in _rounds(folder) if "ap_bev_r40_strict" in r]


ADAPT_STAGES = ("adapt-", "pvrcnn_adapt-")  # prefixes of the self-training stages (PointRCNN, PV-RCNN)


def _eval_path(stage: str, folder: Path) -> Path:
    if stage.startswith(ADAPT_STAGES):
        last = _rounds(folder)[-1]["round"]
        return folder / "run" / f"round_{last:02d}" / "eval.json"
    return folder / "eval.json"


def _ap(ev: dict, metric: str, overlap: str, cls: str, rng: str):
    return ev["ap"]["R40"][overlap][metric][cls][rng]


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.1f}"


def _lr_text(lr) -> str:
    return f"{lr:g}" if lr is not None else "the detector config's"


def _md_table(head: list, rows: list) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _ap_table(evals: dict, rows, metric: str, overlap: str, prefix=()) -> str:
    head = list(prefix) + [f"{c} {r}" for c in CLASSES for r in RANGES]
    out = []
    for row in rows:
        *lead, stage = row
        ev = evals.get(stage)
        vals = [_fmt(_ap(ev, metric, overlap, c, r)) if ev else "n/a" for c in CLASSES for r in RANGES]
        out.append(list(lead) + vals)
    return _md_table(head, out)


# --------------------------------------------------------------------------- pseudo-label quality


def pseudo_label_quality(pseudo, dataset, thresholds=STRICT_BEV) -> dict:
    """Precision and recall of pseudo-labels against the ground truth of the
    scans they cover: per class, greedy matching by score at BEV IoU
    `thresholds` (the strict set). {class: {"tp", "n", "gt", "precision", "recall"}}."""
    from rote.geometry.boxes import iou_bev

    out = {c: {"tp": 0, "n": 0, "gt": 0} for c in thresholds}
    for d in pseudo:
        gt_boxes, gt_names = dataset.boxes(str(d["frame_id"]))
        names = np.asarray(d["name"]).astype(str)
        boxes = np.asarray(d["boxes_lidar"], np.float64).reshape(-1, 7)
        scores = np.asarray(d["score"], np.float64)
        for c, thr in thresholds.items():
            det = boxes[names == c]
            sc = scores[names == c]
            gt = gt_boxes[gt_names == c]
            out[c]["n"] += len(det)
            out[c]["gt"] += len(gt)
            if not len(det) or not len(gt):
                continue
            iou = iou_bev(det[np.argsort(-sc, kind="stable")], gt)
            free = np.ones(len(gt), bool)
            for row in iou:
                cand = np.where(free & (row >= thr), row, -1.0)
                j = int(np.argmax(cand))
                if cand[j] >= thr:
                    free[j] = False
                    out[c]["tp"] += 1
    for q in out.values():
        q["precision"] = 100.0 * q["tp"] / q["n"] if q["n"] else None
        q["recall"] = 100.0 * q["tp"] / q["gt"] if q["gt"] else None
    return out


# --------------------------------------------------------------------------- figures


def plot_rounds(curves: dict, baselines: dict, path: Path) -> Path:
    """Figure 3: AP_BEV (strict, 0-80 m) per round for each run, one panel per class."""
    plt = _plt()
    from matplotlib.ticker import MaxNLocator

    fig, axes = plt.subplots(1, len(CLASSES), figsize=(5 * len(CLASSES), 4), squeeze=False)
    for ax, c in zip(axes[0], CLASSES):
        for run, recs in curves.items():
            ax.plot(
                [r["round"] for r in recs],
                [r["ap_bev_r40_strict"][c]["0-80"] for r in recs],
                "o-",
                label=RUN_LABELS.get(run, run),
                lw=2 if run == "rote-da" else 1,
            )
        for (label, v), style in zip(baselines.items(), ("k--", "k:", "k-.")):
            if v is not None and v.get(c) is not None:
                ax.axhline(v[c], ls=style[1:], c="k", lw=1, label=label)
        ax.set_title(c)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("self-training round (0 = source model)")
        ax.set_ylabel("AP_BEV R40, strict IoU, 0-80 m (%)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_pr(results: dict, path: Path) -> Path:
    """Figure 4: precision-recall curves (AP_BEV, strict IoU, 0-80 m) of the ablated variants."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(CLASSES), figsize=(5 * len(CLASSES), 4), squeeze=False)
    for ax, c in zip(axes[0], CLASSES):
        for label, res in results.items():
            cur = res.curve("bev", c, "0-80", overlap="strict")
            rec, prec = np.asarray(cur["recall"]), np.asarray(cur["precision"])
            keep = rec > 0
            ax.plot(rec[keep], prec[keep], label=label, lw=2 if label == "Rote-DA" else 1)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{c} (BEV IoU {STRICT_BEV[c]:g}, 0-80 m)")
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _bev_axes(ax, points, tau, title):
    keep = (points[:, 0] > 0) & (points[:, 0] < 80) & (np.abs(points[:, 1]) < 40)
    p, t = points[keep], tau[keep]
    order = np.argsort(-t)
    sc = ax.scatter(p[order, 0], p[order, 1], c=t[order], s=0.4, cmap="viridis", vmin=0, vmax=1)
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    return sc


def _boxes(ax, boxes, color, label, ls="-"):
    from rote.apps.plots import bev_outline

    for i, b in enumerate(np.asarray(boxes).reshape(-1, 7)):
        c = bev_outline(b)
        ax.plot(c[:, 0], c[:, 1], c=color, lw=1.1, ls=ls, label=label if i == 0 else None)


def plot_detections(ds, fid, tau, gt, dets: dict, path: Path, min_score: float) -> Path:
    """A target val scan from above, coloured by PP-score, with the ground
    truth and each method's detections (score >= min_score)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 8))
    sc = _bev_axes(
        ax,
        ds.points(fid),
        tau,
        f"target val scan {fid}: points by PP-score; boxes: ground truth and detections (score >= {min_score:g})",
    )
    _boxes(ax, gt, "limegreen", "ground truth")
    for (label, d), color in zip(dets.items(), ("gold", "cyan", "orange", "red")):
        s = np.asarray(d["score"])
        _boxes(ax, np.asarray(d["boxes_lidar"])[s >= min_score], color, label, ls="--")
    fig.colorbar(sc, ax=ax, fraction=0.04, label="PP-score (1 = persistent)")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def plot_filters(ds, det: dict, tau, fb_keep, po_keep, gt, path: Path) -> Path:
    """A target train scan: round 1's detections split by what FB-F and
    PO-F did to them."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 8))
    sc = _bev_axes(
        ax,
        ds.points(str(det["frame_id"])),
        tau,
        f"target train scan {det['frame_id']}: round-1 detections through the filters",
    )
    boxes = np.asarray(det["boxes_lidar"]).reshape(-1, 7)
    _boxes(ax, gt, "limegreen", "ground truth")
    _boxes(ax, boxes[fb_keep & po_keep], "cyan", "kept (pseudo-label)")
    _boxes(ax, boxes[~fb_keep], "red", "removed by FB-F", ls="--")
    _boxes(ax, boxes[fb_keep & ~po_keep], "orange", "removed by PO-F only", ls=":")
    fig.colorbar(sc, ax=ax, fraction=0.04, label="PP-score (1 = persistent)")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return _save(fig, path)


def plot_times(records: dict, path: Path) -> Path:
    plt = _plt()
    names = list(records)
    wall = [records[n]["wall_s"] / 60 for n in names]
    cpu = [records[n]["cpu_s"] / 60 for n in names]
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(names) + 1.5))
    y = np.arange(len(names))
    ax.barh(y - 0.2, wall, 0.4, label="wall")
    ax.barh(y + 0.2, cpu, 0.4, label="CPU")
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlabel("minutes")
    ax.legend()
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------- the report


def _machine() -> dict:
    import os

    import torch

    import rote

    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    commit = _git_commit(Path(__file__).resolve().parent)
    return {
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "rote": rote.__version__,
        "git_commit": commit,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def _git_commit(package_dir: Path) -> str | None:
    """The short commit of the checkout `package_dir` (rote's package folder)
    lies in, or None when rote is installed elsewhere: git would otherwise
    answer for whatever repository encloses site-packages."""
    try:

        def git(*args):
            return subprocess.run(
                ["git", *args], cwd=package_dir, capture_output=True, text=True, timeout=10
            ).stdout.strip()

        top = git("rev-parse", "--show-toplevel")
        if not top or (Path(top).resolve() / package_dir.name) != package_dir:
            return None
        return git("rev-parse", "--short", "HEAD") or None
    except (OSError, subprocess.SubprocessError):
        return None


def _pick_scan(ds, frame_ids):
    """The scan with the most labelled objects (ties: the first)."""
    best, best_n = frame_ids[0], -1
    for f in frame_ids:
        _, names = ds.boxes(f)
        n = len(set(names) & set(CLASSES)) * 100 + len(names)  # prefer scans showing every class
        if n > best_n:
            best, best_n = f, n
    return best


def write_report(out, settings: dict, folders: dict, records: dict, *, echo=True) -> Path:
    """Write OUT/report.md, OUT/report.json and OUT/figures/*.png from the
    stage folders; print the tables when `echo`."""
    from rote.apps.diagnose import format_size_table
    from rote.data import KittiDataset
    from rote.data.detections import load_detections
    from rote.data.traversals import read_traversals
    from rote.eval import annotations as eval_io
    from rote.eval.bootstrap import paired_bootstrap, scan_blocks
    from rote.eval.kitti import evaluate_by_range
    from rote.sim.counts import count_objects

    out = Path(out)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    target = folders["target"] / "data"
    pp_data = folders["ppscore"] / "data"
    val = KittiDataset(target, "val")
    train = KittiDataset(pp_data, "train")
    rounds = settings["rounds"]
    runs = [s.split("-", 1)[1] for s in folders if s.startswith("adapt-")]
    evals = {
        st: json.loads(_eval_path(st, folders[st]).read_text())
        for st in folders
        if st in ("source_val", "no_adaptation", "in_domain", "sn", "pvrcnn_no_adaptation")
        or st.startswith(ADAPT_STAGES)
    }
    table1 = TABLE1 + tuple(r for r in TABLE1_PVRCNN if r[1] in evals)
    md = [f"# rote demo: Rote-DA on the built-in worlds (`{settings.get('preset', '?')}`)", ""]
    w_s, w_t = records["source"]["info"], records["target"]["info"]
    md += [
        f"Source `{settings['source']['preset']}` ({w_s['scans']} scans, trained on split "
        f"`{settings['source'].get('split', 'train')}`) -> target `{settings['target']['preset']}` "
        f"({w_t['splits']['train']} train scans without labels, {w_t['splits']['val']} val scans in another part "
        f"of the town), {settings['target']['traversals']} traversals; detector `{settings['config']}`; "
        f"{rounds} self-training rounds of {settings['epochs_per_round']} epoch(s), maximum learning rate "
        f"{_lr_text(settings.get('self_training_lr'))}; seed {settings['seed']}. "
        f"AP in %, KITTI metric, 40 recall points, depth ranges by camera z (Rote-DA's convention). "
        f"Self-training rows are the last round (R{rounds}).",
        "",
    ]
    num_gt = evals["no_adaptation"]["num_gt"]
    empty = [f"{c} {r}" for c in CLASSES for r in RANGES if num_gt[c][r] == 0]
    # Each object is labelled in every scan that sees it: the AP of a class
    # rests on its objects, not its boxes.
    val_objects = count_objects(target, val.frame_ids, CLASSES)
    md += [
        "Ground truth in target val (0-80 m): "
        + ", ".join(f"{c} {num_gt[c]['0-80']} boxes of {val_objects[c]['objects']} objects" for c in CLASSES)
        + " (an object is labelled in every scan that sees it; on a class with few objects, AP moves by "
        "several points when one of them is found or missed)."
        + (" Cells without ground truth score 0, as in the KITTI devkit: " + "; ".join(empty) + "." if empty else ""),
        "",
    ]

    # Table 1 and its variants.
    md += ["## Table 1: adaptation kitti-like -> lyft-like", ""]
    for metric, overlap, title in (
        ("bev", "strict", "AP_BEV, strict IoU (0.7 / 0.5 / 0.5)"),
        ("3d", "strict", "AP_3D, strict IoU (0.7 / 0.5 / 0.5)"),
        ("bev", "loose", "AP_BEV, loose IoU (0.5 / 0.25 / 0.25)"),
        ("3d", "loose", "AP_3D, loose IoU (0.5 / 0.25 / 0.25)"),
    ):
        md += [f"### {title}", "", _ap_table(evals, table1, metric, overlap, prefix=("Method",)), ""]
    closed = gap_closed(evals, CLASSES)
    md += [
        "### The share of the No Adaptation to In Domain gap closed (AP_BEV strict, 0-80 m)",
        "",
        _md_table(
            ["Method", *CLASSES],
            [[label] + [_pct(closed[st][c]) for c in CLASSES] for label, st in TABLE1[2:] if st in closed],
        ),
        "",
        "(AP - No Adaptation) / (In Domain - No Adaptation), in %; n/a where In Domain is not above No "
        "Adaptation (no gap to close). The paper's Rote-DA closes 58 / 77 / 91 % on Lyft.",
        "",
    ]
    if "pvrcnn_no_adaptation" in evals:
        md += [
            "PV-RCNN rows: the same source and target with PV-RCNN (`"
            + str(settings.get("pvrcnn_config"))
            + "` config); its Rote-DA is PO-F + FB-F, as PV-RCNN has no "
            "point classification stage for FB-S (docs/method.md §5).",
            "",
        ]

    # How large the domain gap of each class is: the source model on a world
    # of its own domain (no gap) against No Adaptation on the target.
    w_h = records["source_val"]["info"]
    home_objects = count_objects(
        folders["source_val"] / "data", KittiDataset(folders["source_val"] / "data", "trainval").frame_ids, CLASSES
    )
    gap_rows = (
        ("Source model, held-out source-domain world", "source_val"),
        ("No Adaptation (the source model on target val)", "no_adaptation"),
        ("In Domain (trained on the target's labels), target val", "in_domain"),
    )
    domain_gap = {
        c: {st: {o: _ap(evals[st], "bev", o, c, "0-80") for o in ("strict", "loose")} for _, st in gap_rows}
        for c in CLASSES
    }
    md += [
        "## The domain gap per class (AP_BEV 0-80 m, strict; loose in brackets)",
        "",
        _md_table(
            ["", *CLASSES],
            [
                [label] + [f"{_fmt(domain_gap[c][st]['strict'])} ({_fmt(domain_gap[c][st]['loose'])})" for c in CLASSES]
                for label, st in gap_rows
            ]
            + [
                ["Gap: held-out source world minus No Adaptation"]
                + [
                    f"{domain_gap[c]['source_val']['strict'] - domain_gap[c]['no_adaptation']['strict']:+.1f}"
                    for c in CLASSES
                ]
            ],
        ),
        "",
        f"The held-out world is `{settings['source_val']['preset']}` simulated with another seed"
        + (
            f" and the traffic of `{settings['source_val']['traffic_of']}` (the target's prevalence of each "
            "class, on which AP depends)"
            if settings["source_val"].get("traffic_of")
            else ""
        )
        + f" ({w_h['scans']} scans; "
        + ", ".join(f"{c} {home_objects[c]['objects']} objects" for c in CLASSES)
        + "). A class whose gap is about 0 (or negative) has nothing for adaptation to win: the source model is "
        "as good on the target as at home, self-training can only keep it there, and In Domain need not "
        "be above No Adaptation.",
        "",
    ]

    # Table 3.
    md += ["## Table 3: ablation (AP_BEV, strict IoU)", ""]
    if all(r[3] in evals for r in ABLATION):
        rows = [("x" if a else "", "x" if b else "", "x" if c else "", st) for a, b, c, st in ABLATION]
        rows.append(("No Adaptation", "", "", "no_adaptation"))
        md += [
            _ap_table(evals, rows, "bev", "strict", prefix=("PO-F", "FB-F", "FB-S")),
            "",
            "The row without any component is vanilla self-training (score >= 0.6).",
            "",
        ]
    else:
        md += ["(not run: the demo ran without the ablation)", ""]

    # Targets, with how much of each difference the val split resolves.
    gt_val = eval_io.read_label_dir(val.data_dir / "label_2", list(val.frame_ids))
    drives = read_traversals(target / "traversals.json")
    blocks = scan_blocks(list(val.frame_ids), drives.traversal_of, BOOTSTRAP_BLOCK)

    def ap080(stage, c):
        return _ap(evals[stage], "bev", "strict", c, "0-80")

    def val_dets(stage):
        return load_detections(_eval_path(stage, folders[stage]).parent / "val_result.pkl")

    def target_checks(prefix):
        ours = val_dets(prefix + "adapt-rote-da")
        vs = {
            "no_adaptation": paired_bootstrap(
                gt_val, ours, val_dets(prefix + "no_adaptation"), CLASSES, blocks, n=BOOTSTRAP_N
            )
        }
        if prefix + "adapt-vanilla" in evals:
            vs["vanilla"] = paired_bootstrap(
                gt_val, ours, val_dets(prefix + "adapt-vanilla"), CLASSES, blocks, n=BOOTSTRAP_N
            )
        out = []
        for c in CLASSES:
            a, b = ap080(prefix + "adapt-rote-da", c), ap080(prefix + "no_adaptation", c)
            v = ap080(prefix + "adapt-vanilla", c) if "vanilla" in vs else None
            out.append(
                {
                    "class": c,
                    "rote_da": a,
                    "no_adaptation": b,
                    "vanilla": v,
                    "beats_no_adaptation": a > b,
                    "beats_vanilla": None if v is None else a > v,
                    "vs_no_adaptation": vs["no_adaptation"][c],
                    "vs_vanilla": vs.get("vanilla", {}).get(c),
                }
            )
        return out

    def diff_cell(d):
        if d is None:
            return "-"
        return f"{d['diff']:+.1f} [{d['low']:+.1f}, {d['high']:+.1f}], p {d['p_a_better']:.2f}"

    def targets_table(rows):
        return _md_table(
            [
                "class",
                "Rote-DA",
                "No Adaptation",
                "Vanilla ST",
                "Rote-DA > No Adaptation",
                "Rote-DA - No Adaptation",
                "Rote-DA > Vanilla ST",
                "Rote-DA - Vanilla ST",
            ],
            [
                [
                    k["class"],
                    _fmt(k["rote_da"]),
                    _fmt(k["no_adaptation"]),
                    _fmt(k["vanilla"]),
                    "yes" if k["beats_no_adaptation"] else "no",
                    diff_cell(k["vs_no_adaptation"]),
                    "-" if k["beats_vanilla"] is None else ("yes" if k["beats_vanilla"] else "no"),
                    diff_cell(k["vs_vanilla"]),
                ]
                for k in rows
            ],
        )

    bootstrap_note = (
        f"Differences: Rote-DA minus the other, with the 90 % interval over {BOOTSTRAP_N:,} paired "
        f"bootstrap resamples of the val scans (blocks of {BOOTSTRAP_BLOCK} consecutive scans of a "
        "drive, which see the same objects) and p, the share of resamples in which Rote-DA is higher. "
        "It covers which val scans were drawn, not training noise: the same round retrained with "
        "another seed moves a class by several points too."
    )
    checks = target_checks("")
    md += ["## The targets (AP_BEV strict, 0-80 m)", "", targets_table(checks), "", bootstrap_note, ""]
    checks_pv = None
    if "pvrcnn_adapt-rote-da" in evals:
        checks_pv = target_checks("pvrcnn_")
        md += ["PV-RCNN (Rote-DA = PO-F + FB-F):", "", targets_table(checks_pv), ""]

    # Figure 3: rounds.
    curves = {r: _evaluated_rounds(folders[f"adapt-{r}"]) for r in runs}
    base = {
        "No Adaptation": {c: ap080("no_adaptation", c) for c in CLASSES},
        "In Domain": {c: ap080("in_domain", c) for c in CLASSES},
        "SN": {c: ap080("sn", c) for c in CLASSES},
    }
    plot_rounds(curves, base, figs / "rounds.png")
    md += ["## Figure 3: AP against self-training rounds", "", "![AP_BEV per round](figures/rounds.png)", ""]

    # Figure 4: PR curves of the ablated variants.
    pr = {}
    for label, st in [("No Adaptation", "no_adaptation")] + [
        (RUN_LABELS[s.split("-", 1)[1]], s) for *_, s in ABLATION if s in folders
    ]:
        gt, dets = eval_io.align(gt_val, val_dets(st))
        pr[label] = evaluate_by_range(gt, dets, CLASSES, ranges=((0, 80),), metrics=("bev",))
    plot_pr(pr, figs / "pr_curves.png")
    md += [
        "## Figure 4: precision-recall curves (AP_BEV, strict IoU, 0-80 m, last round)",
        "",
        "![PR curves](figures/pr_curves.png)",
        "",
    ]

    # Bird's-eye pictures.
    val_pp = [f for f in val.frame_ids if (pp_data / "ppscore" / f"{f}.npy").is_file()]
    pics = {}
    if val_pp:
        fid = _pick_scan(val, val_pp)
        tau = np.load(pp_data / "ppscore" / f"{fid}.npy")
        gt, _ = val.boxes(fid, CLASSES)
        shown = {}
        for label, st in (("No Adaptation", "no_adaptation"), ("Rote-DA", "adapt-rote-da")):
            dets = val_dets(st)
            shown[label] = next(d for d in dets if str(d["frame_id"]) == fid)
        pics["detections"] = plot_detections(val, fid, tau, gt, shown, figs / "bev_detections.png", 0.3)
    # The run's own round-1 decisions (filters.npz of rote.adapt): what FB-F
    # and PO-F kept of the source model's detections, nothing recomputed.
    r1 = folders["adapt-rote-da"] / "run" / "round_01"
    if (r1 / "filters.npz").is_file():
        from rote.adapt import load_decisions

        decided = load_decisions(r1 / "filters.npz")
        dets1 = [
            d
            for d in load_detections(r1 / "detections.pkl")
            if str(d["frame_id"]) in decided and (pp_data / "ppscore" / f"{d['frame_id']}.npy").is_file()
        ]
        if dets1:
            fid = _pick_scan(train, [str(d["frame_id"]) for d in dets1])
            det = next(d for d in dets1 if str(d["frame_id"]) == fid)
            tau = np.load(pp_data / "ppscore" / f"{fid}.npy")
            gt, _ = train.boxes(fid, CLASSES)
            pics["filters"] = plot_filters(
                train, det, tau, decided[fid]["fbf"], decided[fid]["pof"], gt, figs / "bev_filters.png"
            )
    md += [
        "## Bird's-eye views of target scans",
        "",
        "Points coloured by PP-score (yellow: persistent background; dark: points that the other traversals "
        "did not see there, i.e. likely mobile objects).",
        "",
    ]
    if "detections" in pics:
        md += [
            "Ground truth (green), No Adaptation (yellow, dashed) and Rote-DA (cyan, dashed) on a target val scan:",
            "",
            "![detections](figures/bev_detections.png)",
            "",
        ]
    if "filters" in pics:
        md += [
            "Round 1 of Rote-DA on a target train scan: the source model's detections kept as pseudo-labels "
            "(cyan), removed by FB-F (red) and removed by PO-F only (orange):",
            "",
            "![filters](figures/bev_filters.png)",
            "",
        ]

    # Box sizes: does the detector measure them?
    size_path = folders["size"] / "size.json" if "size" in folders else None
    sizes = json.loads(size_path.read_text()) if size_path is not None and size_path.is_file() else None
    if sizes:
        md += [
            "## Box sizes: measured or a prior? (`rote diagnose size`)",
            "",
            "Objects the camera's view leaves whole; predicted size with the true box as RoI (gt-RoI) and of "
            "the matched detection (BEV IoU >= 0.5), mean +- std (correlation with the truth, objects); "
            "stretch: the predicted length when the object's points are stretched x1.2 along its length, over "
            "the length without (1.2 for a head that measures extent, 1.0 for a size prior).",
            "",
        ]
        for name, title in SIZE_ROWS:
            if name in sizes:
                md += [format_size_table(sizes[name], title), ""]

    # PP-score quality.
    rep_path = pp_data / "ppscore" / "report.json"
    pp_rep = json.loads(rep_path.read_text()) if rep_path.is_file() else None
    md += ["## PP-score quality", ""]
    if pp_rep:
        rows = [
            [
                "mobile objects (all)",
                _fmt3(pp_rep["mobile"]["auroc"]),
                _fmt3(pp_rep["mobile"]["mean_tau"]),
                f"{pp_rep['mobile']['points']:,}",
            ]
        ]
        rows += [
            [k.replace(":", " "), _fmt3(e["auroc"]), _fmt3(e["mean_tau"]), f"{e['points']:,}"]
            for k, e in sorted(pp_rep["classes"].items())
        ]
        md += [
            f"AUROC of 1 - PP-score, object points against background points (background mean PP-score "
            f"{_fmt3(pp_rep['background_mean_tau'])}); parked cars that never move are not mobile.",
            "",
            _md_table(["points of", "AUROC", "mean PP-score", "count"], rows),
            "",
        ]
    else:
        md += ["(no report: the target has no point labels)", ""]

    # Pseudo-label quality per round.
    quality = {}
    for r in runs:
        quality[r] = []
        for k in range(1, rounds + 1):
            p = folders[f"adapt-{r}"] / "run" / f"round_{k:02d}" / "pseudo.pkl"
            if p.is_file():
                quality[r].append({"round": k, **pseudo_label_quality(load_detections(p), train)})
    head = ["run", "round"] + [f"{c} P / R (n)" for c in CLASSES]
    rows = []
    for r, qs in quality.items():
        for q in qs:
            rows.append(
                [RUN_LABELS.get(r, r), q["round"]]
                + [f"{_fmt(q[c]['precision'])} / {_fmt(q[c]['recall'])} ({q[c]['n']})" for c in CLASSES]
            )
    md += [
        "## Pseudo-label precision and recall per round",
        "",
        "Against the target train labels (never used for training), BEV IoU 0.7 / 0.5 / 0.5, greedy by score; "
        "n = pseudo-labels of the class.",
        "",
        _md_table(head, rows),
        "",
    ]

    # Times and machine.
    plot_times(records, figs / "stage_times.png")
    rows = [
        [n, rec.get("status", ""), f"{rec['wall_s']:.0f}", f"{rec['cpu_s']:.0f}", rec.get("device", "")]
        for n, rec in records.items()
    ]
    total_w = sum(rec["wall_s"] for rec in records.values())
    total_c = sum(rec["cpu_s"] for rec in records.values())
    rows.append(["total", "", f"{total_w:.0f}", f"{total_c:.0f}", ""])
    mach = _machine()
    md += [
        "## Time per stage",
        "",
        "Wall and CPU seconds when the stage ran (CPU: user + system of the process and its finished workers, "
        "all threads).",
        "",
        _md_table(["stage", "this run", "wall s", "CPU s", "device"], rows),
        "",
        "![stage times](figures/stage_times.png)",
        "",
        "## Machine and versions",
        "",
        _md_table(["", ""], [[k, v] for k, v in mach.items()]),
        "",
        f"Written {time.strftime('%Y-%m-%d %H:%M:%S')}.",
        "",
    ]

    text = "\n".join(md)
    atomic_write_text(out / "report.md", text)
    atomic_write_text(
        out / "report.json",
        json.dumps(
            {
                "settings": settings,
                "evals": evals,
                "val_objects": val_objects,
                "domain_gap": domain_gap,
                "gap_closed": closed,
                "sizes": sizes,
                "source_val_objects": home_objects,
                "targets": checks,
                "targets_pvrcnn": checks_pv,
                "ppscore": pp_rep,
                "pseudo_labels": quality,
                "rounds": curves,
                "stages": records,
                "machine": mach,
            },
            indent=1,
            default=str,
        ),
    )
    if echo:
        print("\n".join(line for line in md if not line.startswith("![")), flush=True)
        print(f"\nreport: {out / 'report.md'} (figures in {figs})", flush=True)
    return out / "report.md"


def gap_closed(evals: dict, classes) -> dict:
    """{stage: {class: share in % of the No Adaptation to In Domain gap of
    AP_BEV strict 0-80 m that the stage closes, None where In Domain is not
    above No Adaptation}} for every stage in `evals`."""
    out = {}
    for st in evals:
        out[st] = {}
        for c in classes:
            na = _ap(evals["no_adaptation"], "bev", "strict", c, "0-80")
            gap = _ap(evals["in_domain"], "bev", "strict", c, "0-80") - na
            out[st][c] = 100.0 * (_ap(evals[st], "bev", "strict", c, "0-80") - na) / gap if gap > 0 else None
    return out


def _pct(v) -> str:
    return "n/a" if v is None else f"{v:.0f} %"


def _fmt3(v) -> str:
    return "-" if v is None else f"{v:.3f}"
