"""The sections of ``report.md``, each a function of the collected
:class:`~rote.apps.report.collect.ReportData` that returns its markdown as
a list of blocks (joined by newlines; an empty line between paragraphs is
an empty block)."""

from __future__ import annotations

import time

import numpy as np

from rote.apps.report.collect import ABLATION, BOOTSTRAP_BLOCK, BOOTSTRAP_N, CLASSES, RANGES, RUN_LABELS, ap_of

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
# The rows of the domain-gap table: (label, stage).
GAP_ROWS = (
    ("Source model, held-out source-domain world", "source_val"),
    ("No Adaptation (the source model on target val)", "no_adaptation"),
    ("In Domain (trained on the target's labels), target val", "in_domain"),
)
# The size diagnostic's tables: (the demo's size.json key, title).
SIZE_ROWS = (
    ("source_val", "The source model, held-out source-domain world"),
    ("no_adaptation", "No Adaptation (the source model), target val"),
    ("in_domain", "In Domain, target val"),
    ("adapt-rote-da", "Rote-DA, last round, target val"),
)


# --------------------------------------------------------------------------- formatting


def fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and np.isnan(v)) else f"{v:.1f}"


def fmt3(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def pct(v) -> str:
    return "n/a" if v is None else f"{v:.0f} %"


def lr_text(lr) -> str:
    return f"{lr:g}" if lr is not None else "the detector config's"


def md_table(head: list, rows: list) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def ap_table(evals: dict, rows, metric: str, overlap: str, prefix=()) -> str:
    """One row per (*lead cells, stage) of `rows`: the stage's AP by class and depth range."""
    head = list(prefix) + [f"{c} {r}" for c in CLASSES for r in RANGES]
    out = []
    for row in rows:
        *lead, stage = row
        ev = evals.get(stage)
        vals = [fmt(ap_of(ev, metric, overlap, c, r)) if ev else "n/a" for c in CLASSES for r in RANGES]
        out.append(list(lead) + vals)
    return md_table(head, out)


# --------------------------------------------------------------------------- the sections


def intro(d) -> list:
    """The title, the setup, and the ground truth of target val."""
    s, rounds = d.settings, d.settings["rounds"]
    w_s, w_t = d.records["source"]["info"], d.records["target"]["info"]
    num_gt = d.evals["no_adaptation"]["num_gt"]
    empty = [f"{c} {r}" for c in CLASSES for r in RANGES if num_gt[c][r] == 0]
    return [
        f"# rote demo: Rote-DA on the built-in worlds (`{s.get('preset', '?')}`)",
        "",
        f"Source `{s['source']['preset']}` ({w_s['scans']} scans, trained on split "
        f"`{s['source'].get('split', 'train')}`) -> target `{s['target']['preset']}` "
        f"({w_t['splits']['train']} train scans without labels, {w_t['splits']['val']} val scans in another part "
        f"of the town), {s['target']['traversals']} traversals; detector `{s['config']}`; "
        f"{rounds} self-training rounds of {s['epochs_per_round']} epoch(s), maximum learning rate "
        f"{lr_text(s.get('self_training_lr'))}; seed {s['seed']}. "
        f"AP in %, KITTI metric, 40 recall points, depth ranges by camera z (Rote-DA's convention). "
        f"Self-training rows are the last round (R{rounds}).",
        "",
        "Ground truth in target val (0-80 m): "
        + ", ".join(f"{c} {num_gt[c]['0-80']} boxes of {d.val_objects[c]['objects']} objects" for c in CLASSES)
        + " (an object is labelled in every scan that sees it; on a class with few objects, AP moves by "
        "several points when one of them is found or missed)."
        + (" Cells without ground truth score 0, as in the KITTI devkit: " + "; ".join(empty) + "." if empty else ""),
        "",
    ]


def table1(d) -> list:
    """Table 1 in its four variants, the share of the gap closed, and the PV-RCNN note."""
    rows = TABLE1 + tuple(r for r in TABLE1_PVRCNN if r[1] in d.evals)
    md = ["## Table 1: adaptation kitti-like -> lyft-like", ""]
    for metric, overlap, title in (
        ("bev", "strict", "AP_BEV, strict IoU (0.7 / 0.5 / 0.5)"),
        ("3d", "strict", "AP_3D, strict IoU (0.7 / 0.5 / 0.5)"),
        ("bev", "loose", "AP_BEV, loose IoU (0.5 / 0.25 / 0.25)"),
        ("3d", "loose", "AP_3D, loose IoU (0.5 / 0.25 / 0.25)"),
    ):
        md += [f"### {title}", "", ap_table(d.evals, rows, metric, overlap, prefix=("Method",)), ""]
    closed = d.gap_closed
    md += [
        "### The share of the No Adaptation to In Domain gap closed (AP_BEV strict, 0-80 m)",
        "",
        md_table(
            ["Method", *CLASSES],
            [[label] + [pct(closed[st][c]) for c in CLASSES] for label, st in TABLE1[2:] if st in closed],
        ),
        "",
        "(AP - No Adaptation) / (In Domain - No Adaptation), in %; n/a where In Domain is not above No "
        "Adaptation (no gap to close). The paper's Rote-DA closes 58 / 77 / 91 % on Lyft.",
        "",
    ]
    if "pvrcnn_no_adaptation" in d.evals:
        md += [
            "PV-RCNN rows: the same source and target with PV-RCNN (`"
            + str(d.settings.get("pvrcnn_config"))
            + "` config); its Rote-DA is PO-F + FB-F, as PV-RCNN has no "
            "point classification stage for FB-S (docs/method.md §5).",
            "",
        ]
    return md


def domain_gap(d) -> list:
    """How large the domain gap of each class is: the source model on a world
    of its own domain (no gap) against No Adaptation on the target."""
    gap, home = d.domain_gap, d.settings["source_val"]
    return [
        "## The domain gap per class (AP_BEV 0-80 m, strict; loose in brackets)",
        "",
        md_table(
            ["", *CLASSES],
            [
                [label] + [f"{fmt(gap[c][st]['strict'])} ({fmt(gap[c][st]['loose'])})" for c in CLASSES]
                for label, st in GAP_ROWS
            ]
            + [
                ["Gap: held-out source world minus No Adaptation"]
                + [f"{gap[c]['source_val']['strict'] - gap[c]['no_adaptation']['strict']:+.1f}" for c in CLASSES]
            ],
        ),
        "",
        f"The held-out world is `{home['preset']}` simulated with another seed"
        + (
            f" and the traffic of `{home['traffic_of']}` (the target's prevalence of each class, on which AP depends)"
            if home.get("traffic_of")
            else ""
        )
        + f" ({d.records['source_val']['info']['scans']} scans; "
        + ", ".join(f"{c} {d.source_val_objects[c]['objects']} objects" for c in CLASSES)
        + "). A class whose gap is about 0 (or negative) has nothing for adaptation to win: the source model is "
        "as good on the target as at home, self-training can only keep it there, and In Domain need not "
        "be above No Adaptation.",
        "",
    ]


def ablation(d) -> list:
    """Table 3, where the demo ran the ablation."""
    md = ["## Table 3: ablation (AP_BEV, strict IoU)", ""]
    if not all(r[3] in d.evals for r in ABLATION):
        return md + ["(not run: the demo ran without the ablation)", ""]
    rows = [("x" if a else "", "x" if b else "", "x" if c else "", st) for a, b, c, st in ABLATION]
    rows.append(("No Adaptation", "", "", "no_adaptation"))
    return md + [
        ap_table(d.evals, rows, "bev", "strict", prefix=("PO-F", "FB-F", "FB-S")),
        "",
        "The row without any component is vanilla self-training (score >= 0.6).",
        "",
    ]


def _diff_cell(diff) -> str:
    if diff is None:
        return "-"
    return f"{diff['diff']:+.1f} [{diff['low']:+.1f}, {diff['high']:+.1f}], p {diff['p_a_better']:.2f}"


def _targets_table(rows) -> str:
    return md_table(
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
                fmt(k["rote_da"]),
                fmt(k["no_adaptation"]),
                fmt(k["vanilla"]),
                "yes" if k["beats_no_adaptation"] else "no",
                _diff_cell(k["vs_no_adaptation"]),
                "-" if k["beats_vanilla"] is None else ("yes" if k["beats_vanilla"] else "no"),
                _diff_cell(k["vs_vanilla"]),
            ]
            for k in rows
        ],
    )


def targets(d) -> list:
    """The targets, with how much of each difference the val split resolves."""
    bootstrap_note = (
        f"Differences: Rote-DA minus the other, with the 90 % interval over {BOOTSTRAP_N:,} paired "
        f"bootstrap resamples of the val scans (blocks of {BOOTSTRAP_BLOCK} consecutive scans of a "
        "drive, which see the same objects) and p, the share of resamples in which Rote-DA is higher. "
        "It covers which val scans were drawn, not training noise: the same round retrained with "
        "another seed moves a class by several points too."
    )
    md = ["## The targets (AP_BEV strict, 0-80 m)", "", _targets_table(d.targets), "", bootstrap_note, ""]
    if d.targets_pvrcnn is not None:
        md += ["PV-RCNN (Rote-DA = PO-F + FB-F):", "", _targets_table(d.targets_pvrcnn), ""]
    return md


def figures(drawn: dict) -> list:
    """Figures 3 and 4 and the bird's-eye views (`drawn`: {name: path} of
    the figures drawn, :func:`rote.apps.report.figures.draw_figures`)."""
    md = [
        "## Figure 3: AP against self-training rounds",
        "",
        "![AP_BEV per round](figures/rounds.png)",
        "",
        "## Figure 4: precision-recall curves (AP_BEV, strict IoU, 0-80 m, last round)",
        "",
        "![PR curves](figures/pr_curves.png)",
        "",
        "## Bird's-eye views of target scans",
        "",
        "Points coloured by PP-score (yellow: persistent background; dark: points that the other traversals "
        "did not see there, i.e. likely mobile objects).",
        "",
    ]
    if "detections" in drawn:
        md += [
            "Ground truth (green), No Adaptation (yellow, dashed) and Rote-DA (cyan, dashed) on a target val scan:",
            "",
            "![detections](figures/bev_detections.png)",
            "",
        ]
    if "filters" in drawn:
        md += [
            "Round 1 of Rote-DA on a target train scan: the source model's detections kept as pseudo-labels "
            "(cyan), removed by FB-F (red) and removed by PO-F only (orange):",
            "",
            "![filters](figures/bev_filters.png)",
            "",
        ]
    return md


def box_sizes(d) -> list:
    """The size diagnostic: does the detector measure box sizes? (Nothing where it did not run.)"""
    from rote.apps.diagnose import format_size_table

    if not d.sizes:
        return []
    md = [
        "## Box sizes: measured or a prior? (`rote diagnose size`)",
        "",
        "Objects the camera's view leaves whole; predicted size with the true box as RoI (gt-RoI) and of "
        "the matched detection (BEV IoU >= 0.5), mean +- std (correlation with the truth, objects); "
        "stretch: the predicted length when the object's points are stretched x1.2 along its length, over "
        "the length without (1.2 for a head that measures extent, 1.0 for a size prior).",
        "",
    ]
    for name, title in SIZE_ROWS:
        if name in d.sizes:
            md += [format_size_table(d.sizes[name], title), ""]
    return md


def ppscore_quality(d) -> list:
    """AUROC of the PP-scores against the target's point labels."""
    rep = d.ppscore
    md = ["## PP-score quality", ""]
    if not rep:
        return md + ["(no report: the target has no point labels)", ""]
    mobile = rep["mobile"]
    rows = [["mobile objects (all)", fmt3(mobile["auroc"]), fmt3(mobile["mean_tau"]), f"{mobile['points']:,}"]]
    rows += [
        [k.replace(":", " "), fmt3(e["auroc"]), fmt3(e["mean_tau"]), f"{e['points']:,}"]
        for k, e in sorted(rep["classes"].items())
    ]
    return md + [
        f"AUROC of 1 - PP-score, object points against background points (background mean PP-score "
        f"{fmt3(rep['background_mean_tau'])}); parked cars that never move are not mobile.",
        "",
        md_table(["points of", "AUROC", "mean PP-score", "count"], rows),
        "",
    ]


def pseudo_labels(d) -> list:
    """The pseudo-labels' precision and recall per run and round."""
    head = ["run", "round"] + [f"{c} P / R (n)" for c in CLASSES]
    rows = []
    for r, qs in d.pseudo_labels.items():
        for q in qs:
            rows.append(
                [RUN_LABELS.get(r, r), q["round"]]
                + [f"{fmt(q[c]['precision'])} / {fmt(q[c]['recall'])} ({q[c]['n']})" for c in CLASSES]
            )
    return [
        "## Pseudo-label precision and recall per round",
        "",
        "Against the target train labels (never used for training), BEV IoU 0.7 / 0.5 / 0.5, greedy by score; "
        "n = pseudo-labels of the class.",
        "",
        md_table(head, rows),
        "",
    ]


def times_and_machine(d) -> list:
    """The time of each stage, the machine, and when the report was written."""
    records = d.records
    rows = [
        [n, rec.get("status", ""), f"{rec['wall_s']:.0f}", f"{rec['cpu_s']:.0f}", rec.get("device", "")]
        for n, rec in records.items()
    ]
    total_w = sum(rec["wall_s"] for rec in records.values())
    total_c = sum(rec["cpu_s"] for rec in records.values())
    rows.append(["total", "", f"{total_w:.0f}", f"{total_c:.0f}", ""])
    return [
        "## Time per stage",
        "",
        "Wall and CPU seconds when the stage ran (CPU: user + system of the process and its finished workers, "
        "all threads).",
        "",
        md_table(["stage", "this run", "wall s", "CPU s", "device"], rows),
        "",
        "![stage times](figures/stage_times.png)",
        "",
        "## Machine and versions",
        "",
        md_table(["", ""], [[k, v] for k, v in d.machine.items()]),
        "",
        f"Written {time.strftime('%Y-%m-%d %H:%M:%S')}.",
        "",
    ]
