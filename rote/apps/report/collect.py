"""What the report of `rote demo` shows, read from the stage folders of a
run into one :class:`ReportData`: every stage's AP tables, the objects of
the val sets, the domain gap, the targets with their bootstrap intervals,
the self-training rounds, the precision-recall curves, the size diagnostic,
the PP-scores' quality, the pseudo-labels' precision and recall, and the
machine. The numbers of ``report.json`` are the fields of ReportData
(:meth:`ReportData.to_json`)."""

from __future__ import annotations

import json
import os
import platform
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rote.adapt import EvalFolder
from rote.apps.demo.stages import adapt_run
from rote.eval.kitti import OVERLAPS

CLASSES = ("Car", "Pedestrian", "Cyclist")
RANGES = ("0-30", "30-50", "50-80", "0-80")
ADAPT_STAGES = ("adapt-", "pvrcnn_adapt-")  # prefixes of the self-training stages (PointRCNN, PV-RCNN)
# The other stages evaluated on target val (source_val: on the held-out source-domain world).
EVALUATED = ("source_val", "no_adaptation", "in_domain", "sn", "pvrcnn_no_adaptation")
# The domain gap per class: the source model at home, on the target, and In Domain.
GAP_STAGES = ("source_val", "no_adaptation", "in_domain")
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
# The pseudo-labels' quality is judged at KITTI's strict BEV thresholds (defined in rote.eval.kitti).
STRICT_BEV = {name: OVERLAPS["strict"]["bev"][name.lower()] for name in ("Car", "Pedestrian", "Cyclist")}
# The targets' intervals: bootstrap resamples, and scans per block (8 scans,
# about 40 m of driving: the scans that see the same objects are drawn together).
BOOTSTRAP_N = 1000
BOOTSTRAP_BLOCK = 8


@dataclass
class ReportData:
    """Everything the report shows, from the stage folders of one demo run."""

    settings: dict
    folders: dict  # {stage: its folder}
    records: dict  # {stage: its stage.json record, with "status"}
    pp_data: Path  # the target's data with its PP-scores (the ppscore stage's)
    val: object  # KittiDataset: target val
    train: object  # KittiDataset: target train (pp_data)
    runs: list  # the PointRCNN self-training runs
    evals: dict  # {stage: eval.json}; a self-training stage's is its last round's
    val_objects: dict  # count_objects of target val
    source_val_objects: dict  # and of the held-out source-domain world
    domain_gap: dict  # {class: {stage: {"strict", "loose": AP_BEV 0-80 m}}} of GAP_STAGES
    gap_closed: dict  # gap_closed(evals)
    targets: list  # target_checks() of PointRCNN
    targets_pvrcnn: list | None  # and of PV-RCNN, where it ran
    curves: dict  # {run: the evaluated rounds' records}
    pr: dict  # {label: RangeResult} for Figure 4
    sizes: dict | None  # size.json of the size stage
    ppscore: dict | None  # the PP-score job's report.json
    pseudo_labels: dict  # {run: [{"round", class: pseudo_label_quality}]}
    machine: dict

    def ap080(self, stage: str, cls: str) -> float:
        """AP_BEV (R40, strict, 0-80 m) of a stage."""
        return ap_of(self.evals[stage], "bev", "strict", cls, "0-80")

    def val_dets(self, stage: str) -> list:
        return val_detections(self.folders, stage)

    def to_json(self) -> dict:
        """The fields of report.json, in its order."""
        return {
            "settings": self.settings,
            "evals": self.evals,
            "val_objects": self.val_objects,
            "domain_gap": self.domain_gap,
            "gap_closed": self.gap_closed,
            "sizes": self.sizes,
            "source_val_objects": self.source_val_objects,
            "targets": self.targets,
            "targets_pvrcnn": self.targets_pvrcnn,
            "ppscore": self.ppscore,
            "pseudo_labels": self.pseudo_labels,
            "rounds": self.curves,
            "stages": self.records,
            "machine": self.machine,
        }


def collect(settings: dict, folders: dict, records: dict) -> ReportData:
    """Read a demo run: `folders` {stage: folder}, `records` {stage: record}."""
    from rote.data import KittiDataset
    from rote.data.traversals import read_traversals
    from rote.eval import annotations as eval_io
    from rote.eval.bootstrap import scan_blocks
    from rote.sim.counts import count_objects

    target = folders["target"] / "data"
    pp_data = folders["ppscore"] / "data"
    home = folders["source_val"] / "data"
    val = KittiDataset(target, "val")
    train = KittiDataset(pp_data, "train")
    runs = [s.split("-", 1)[1] for s in folders if s.startswith("adapt-")]
    evals = read_evals(folders)
    gt_val = eval_io.read_label_dir(val.data_dir / "label_2", list(val.frame_ids))
    drives = read_traversals(target / "traversals.json")
    blocks = scan_blocks(list(val.frame_ids), drives.traversal_of, BOOTSTRAP_BLOCK)
    with_pvrcnn = "pvrcnn_adapt-rote-da" in evals
    return ReportData(
        settings=settings,
        folders=folders,
        records=records,
        pp_data=pp_data,
        val=val,
        train=train,
        runs=runs,
        evals=evals,
        # Each object is labelled in every scan that sees it: the AP of a
        # class rests on its objects, not its boxes.
        val_objects=count_objects(target, val.frame_ids, CLASSES),
        source_val_objects=count_objects(home, KittiDataset(home, "trainval").frame_ids, CLASSES),
        domain_gap={
            c: {st: {o: ap_of(evals[st], "bev", o, c, "0-80") for o in ("strict", "loose")} for st in GAP_STAGES}
            for c in CLASSES
        },
        gap_closed=gap_closed(evals, CLASSES),
        targets=target_checks(evals, folders, gt_val, blocks),
        targets_pvrcnn=target_checks(evals, folders, gt_val, blocks, "pvrcnn_") if with_pvrcnn else None,
        curves={r: evaluated_rounds(folders[f"adapt-{r}"]) for r in runs},
        pr=pr_curves(folders, gt_val),
        sizes=read_sizes(folders),
        ppscore=read_json(pp_data / "ppscore" / "report.json"),
        pseudo_labels=pseudo_label_rounds(folders, runs, settings["rounds"], train),
        machine=machine(),
    )


# --------------------------------------------------------------------------- reading the stages


def read_json(path: Path):
    """The JSON file at `path`, or None where there is none."""
    return json.loads(path.read_text()) if path.is_file() else None


def eval_folder(stage: str, folder: Path) -> EvalFolder:
    """Where a stage's evaluation lies: its own folder, or a self-training stage's last round."""
    if stage.startswith(ADAPT_STAGES):
        run = adapt_run(folder)
        return run.round(run.records()[-1]["round"])
    return EvalFolder(folder)


def read_evals(folders: dict) -> dict:
    """{stage: eval.json} of every evaluated stage."""
    return {
        st: json.loads(eval_folder(st, folders[st]).eval_json.read_text())
        for st in folders
        if st in EVALUATED or st.startswith(ADAPT_STAGES)
    }


def val_detections(folders: dict, stage: str) -> list:
    """The detections that a stage's evaluation scored (val_result.pkl)."""
    from rote.data.detections import load_detections

    return load_detections(eval_folder(stage, folders[stage]).val_result)


def evaluated_rounds(folder: Path) -> list[dict]:
    """The rounds of an adapt stage that were evaluated (every one unless it ran with eval_rounds="last")."""
    return [r for r in adapt_run(folder).records() if "ap_bev_r40_strict" in r]


def read_sizes(folders: dict) -> dict | None:
    """size.json of the size diagnostic, where it ran."""
    return read_json(folders["size"] / "size.json") if "size" in folders else None


def ap_of(ev: dict, metric: str, overlap: str, cls: str, rng: str):
    """An AP (R40) of an eval.json."""
    return ev["ap"]["R40"][overlap][metric][cls][rng]


# --------------------------------------------------------------------------- what the numbers say


def target_checks(evals: dict, folders: dict, gt_val, blocks, prefix: str = "") -> list[dict]:
    """Per class: Rote-DA's AP_BEV (strict, 0-80 m) against No Adaptation's
    and Vanilla ST's (where it ran), with the paired bootstrap of each
    difference over blocks of val scans. `prefix`: "pvrcnn_" for PV-RCNN."""
    from rote.eval.bootstrap import paired_bootstrap

    def ap080(stage, c):
        return ap_of(evals[stage], "bev", "strict", c, "0-80")

    def vs(other):
        theirs = val_detections(folders, prefix + other)
        return paired_bootstrap(gt_val, ours, theirs, CLASSES, blocks, n=BOOTSTRAP_N)

    ours = val_detections(folders, prefix + "adapt-rote-da")
    diffs = {"no_adaptation": vs("no_adaptation")}
    if prefix + "adapt-vanilla" in evals:
        diffs["vanilla"] = vs("adapt-vanilla")
    out = []
    for c in CLASSES:
        a, b = ap080(prefix + "adapt-rote-da", c), ap080(prefix + "no_adaptation", c)
        v = ap080(prefix + "adapt-vanilla", c) if "vanilla" in diffs else None
        out.append(
            {
                "class": c,
                "rote_da": a,
                "no_adaptation": b,
                "vanilla": v,
                "beats_no_adaptation": a > b,
                "beats_vanilla": None if v is None else a > v,
                "vs_no_adaptation": diffs["no_adaptation"][c],
                "vs_vanilla": diffs.get("vanilla", {}).get(c),
            }
        )
    return out


def pr_curves(folders: dict, gt_val) -> dict:
    """{label: RangeResult (BEV, 0-80 m)} of No Adaptation and of the
    ablation's variants that ran, on target val (Figure 4)."""
    from rote.eval import annotations as eval_io
    from rote.eval.kitti import evaluate_by_range

    out = {}
    for label, st in [("No Adaptation", "no_adaptation")] + [
        (RUN_LABELS[s.split("-", 1)[1]], s) for *_, s in ABLATION if s in folders
    ]:
        gt, dets = eval_io.align(gt_val, val_detections(folders, st))
        out[label] = evaluate_by_range(gt, dets, CLASSES, ranges=((0, 80),), metrics=("bev",))
    return out


def pseudo_label_rounds(folders: dict, runs: list, rounds: int, train) -> dict:
    """{run: [{"round": k, class: pseudo_label_quality}]} of every round's pseudo-labels."""
    from rote.data.detections import load_detections

    quality = {}
    for r in runs:
        quality[r] = []
        run = adapt_run(folders[f"adapt-{r}"])
        for k in range(1, rounds + 1):
            p = run.round(k).pseudo
            if p.is_file():
                quality[r].append({"round": k, **pseudo_label_quality(load_detections(p), train)})
    return quality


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


def gap_closed(evals: dict, classes) -> dict:
    """{stage: {class: share in % of the No Adaptation to In Domain gap of
    AP_BEV strict 0-80 m that the stage closes, None where In Domain is not
    above No Adaptation}} for every stage in `evals`."""
    out = {}
    for st in evals:
        out[st] = {}
        for c in classes:
            na = ap_of(evals["no_adaptation"], "bev", "strict", c, "0-80")
            gap = ap_of(evals["in_domain"], "bev", "strict", c, "0-80") - na
            out[st][c] = 100.0 * (ap_of(evals[st], "bev", "strict", c, "0-80") - na) / gap if gap > 0 else None
    return out


# --------------------------------------------------------------------------- the machine


def machine() -> dict:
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
    commit = git_commit(Path(rote.__file__).resolve().parent)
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


def git_commit(package_dir: Path) -> str | None:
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
