"""The report of `rote demo`: ``OUT/report.md`` with the paper's tables for
the built-in worlds, ``OUT/report.json`` with every number, and the figures
in ``OUT/figures/``. Reads only the stage folders of :mod:`rote.apps.demo`.

AP values are KITTI-metric AP in percent, 40 recall points, depth ranges by
the Rote-DA convention (docs/method.md §6.2); "strict" is IoU 0.7 / 0.5 / 0.5 (Car /
Pedestrian / Cyclist), "loose" 0.5 / 0.25 / 0.25.

:mod:`~rote.apps.report.collect` reads the stage folders into one
:class:`~rote.apps.report.collect.ReportData`, :mod:`~rote.apps.report.sections`
turns it into the report's sections, :mod:`~rote.apps.report.figures`
draws the figures, and :func:`write_report` puts them together.
"""

from __future__ import annotations

import json
from pathlib import Path

from rote.apps.report import sections
from rote.apps.report.collect import (
    ABLATION,
    ADAPT_STAGES,
    BOOTSTRAP_BLOCK,
    BOOTSTRAP_N,
    CLASSES,
    RANGES,
    RUN_LABELS,
    STRICT_BEV,
    ReportData,
    collect,
    gap_closed,
    git_commit,
    pseudo_label_quality,
)
from rote.apps.report.figures import draw_figures, plot_detections, plot_filters, plot_pr, plot_rounds, plot_times
from rote.apps.report.sections import SIZE_ROWS, TABLE1, TABLE1_PVRCNN
from rote.utils.atomic import atomic_write_text

__all__ = [
    "ABLATION",
    "ADAPT_STAGES",
    "BOOTSTRAP_BLOCK",
    "BOOTSTRAP_N",
    "CLASSES",
    "RANGES",
    "RUN_LABELS",
    "SIZE_ROWS",
    "STRICT_BEV",
    "TABLE1",
    "TABLE1_PVRCNN",
    "ReportData",
    "collect",
    "gap_closed",
    "git_commit",
    "plot_detections",
    "plot_filters",
    "plot_pr",
    "plot_rounds",
    "plot_times",
    "pseudo_label_quality",
    "write_report",
]


def write_report(out, settings: dict, folders: dict, records: dict, *, echo=True) -> Path:
    """Write OUT/report.md, OUT/report.json and OUT/figures/*.png from the
    stage folders; print the tables when `echo`."""
    out = Path(out)
    figs = out / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    data = collect(settings, folders, records)
    drawn = draw_figures(data, figs)
    md = (
        sections.intro(data)
        + sections.table1(data)
        + sections.domain_gap(data)
        + sections.ablation(data)
        + sections.targets(data)
        + sections.figures(drawn)
        + sections.box_sizes(data)
        + sections.ppscore_quality(data)
        + sections.pseudo_labels(data)
        + sections.times_and_machine(data)
    )
    atomic_write_text(out / "report.md", "\n".join(md))
    atomic_write_text(out / "report.json", json.dumps(data.to_json(), indent=1, default=str))
    if echo:
        print("\n".join(line for line in md if not line.startswith("![")), flush=True)
        print(f"\nreport: {out / 'report.md'} (figures in {figs})", flush=True)
    return out / "report.md"
