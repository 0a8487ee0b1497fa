"""`rote diagnose size`: does a detector measure box sizes, or return a prior?

For every labelled object of a dataset that the camera crop leaves whole
(:func:`rote.training.data.boxes_in_view`), per class and depth bin:

* ``gt_roi``: the second stage given the true box as its RoI -- the size it
  predicts from the object's own points, with the proposal's error removed;
* ``detection``: the detection matched to the object (same class, BEV IoU
  >= 0.5, best score first);
* ``stretch``: the object's points stretched along its length (x1.2 about
  its centre, the rest of the scan unchanged) with the same true-box RoI:
  the ratio of predicted lengths. A head that measures extent answers 1.2,
  one that returns a class prior 1.0.

Each cell holds the count, mean and standard deviation of the true and of
the predicted length and width, and their correlation. A detector that
adapts to larger target cars needs predictions that follow the truth
(correlation well above 0, the stretch ratio near its factor).
"""

from __future__ import annotations

import math

import numpy as np
import torch

DEPTH_BINS = ((0.0, 15.0), (15.0, 30.0), (30.0, 50.0), (50.0, 80.0))
# The summary's cells: the bins, then near objects (where the points can show
# a size) and all.
SUMMARY_BINS = DEPTH_BINS + ((0.0, 30.0), (0.0, 80.0))
STRETCH = 1.2
MATCH_IOU = 0.5


def _bin_name(lo, hi) -> str:
    return f"{lo:g}-{hi:g}"


def _stretched(points: torch.Tensor, boxes: np.ndarray, factor: float) -> torch.Tensor:
    """(N, C) points with those inside each box moved away from its centre
    along its heading by `factor`."""
    from rote.geometry.boxes import points_in_boxes

    out = points.clone()
    if not len(boxes):
        return out
    xyz = out[:, :3].double().numpy()
    owner = points_in_boxes(xyz, boxes)
    inside = np.flatnonzero(owner >= 0)
    b = boxes[owner[inside]]
    c, s = np.cos(b[:, 6]), np.sin(b[:, 6])
    d = xyz[inside, :2] - b[:, :2]
    along = d[:, 0] * c + d[:, 1] * s
    xyz[inside, 0] += (factor - 1) * along * c
    xyz[inside, 1] += (factor - 1) * along * s
    out[:, :3] = torch.from_numpy(xyz).to(out.dtype)
    return out


@torch.no_grad()
def _gt_roi_sizes(model, stage_one, boxes: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(K, 3) sizes the second stage predicts for one scan's true boxes used
    as RoIs, from the scan's stage-one outputs (``model._stage_one``)."""
    if not len(boxes):
        return np.zeros((0, 3))
    xyz, point_features, cls_logits, _ = stage_one
    scores = torch.sigmoid(cls_logits).amax(dim=2)
    rois = torch.from_numpy(boxes).float()
    lab = torch.from_numpy(labels).long()
    index = torch.zeros(len(rois), dtype=torch.int64)
    _, codes = model.roi_head(xyz, point_features, scores, rois, index)
    return model.roi_head.decode(codes, rois, lab)[:, 3:6].double().numpy()


def _match_detections(gt: np.ndarray, gt_labels: np.ndarray, det: dict, classes) -> np.ndarray:
    """For each true box, the (3,) size of its matched detection or NaN."""
    from rote.geometry.boxes import iou_bev

    out = np.full((len(gt), 3), np.nan)
    if not len(gt) or not len(det["boxes"]):
        return out
    boxes = det["boxes"].double().numpy()
    labels = det["labels"].numpy()
    iou = iou_bev(boxes, gt)
    iou[labels[:, None] != gt_labels[None, :]] = 0.0
    taken = np.zeros(len(gt), bool)
    for i in np.argsort(-det["scores"].numpy(), kind="stable"):
        cand = np.where(taken, 0.0, iou[i])
        j = int(np.argmax(cand))
        if cand[j] >= MATCH_IOU:
            taken[j] = True
            out[j] = boxes[i, 3:6]
    return out


def collect_sizes(model, dataset, *, split=None, frame_ids=None, progress=True) -> dict:
    """Per object (whole in the camera's view) of the scans: class name,
    depth, true size, size with the true box as RoI, of the matched
    detection (NaN when none) and with its points stretched. Returns a dict
    of equal-length arrays."""
    from tqdm import tqdm

    from rote.data import KittiDataset
    from rote.training.data import DetectionDataset, collate

    if not hasattr(model, "roi_head") or not hasattr(model.roi_head, "pool"):
        raise ValueError("the size diagnostic needs a PointRCNN checkpoint (its RoI head pools points)")
    ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset, split)
    model = model.cpu().eval()
    data = DetectionDataset(ds, model.config, train=False, frame_ids=frame_ids)
    rows = {k: [] for k in ("cls", "depth", "true", "gt_roi", "detection", "stretched")}
    for i in tqdm(range(len(data)), desc="size diagnostic", disable=not progress, unit="scan"):
        sample = data[i]
        gt = sample["gt_boxes"].astype(np.float64)
        whole = sample["gt_size_weight"] > 0
        gt = gt[(gt[:, 7] > 0) & whole]
        if not len(gt):
            continue
        boxes, labels = gt[:, :7], gt[:, 7].astype(np.int64)
        points = torch.from_numpy(sample["points"])
        with torch.no_grad():  # one stage-one pass gives the detections and the gt-RoI sizes
            stage_one = model._stage_one(collate([sample])["points"])
            det = model.detect(*stage_one)[0]
            stretched = model._stage_one(_stretched(points, boxes, STRETCH)[None])
        rows["cls"].append(np.array(model.classes)[labels - 1])
        rows["depth"].append(boxes[:, 0])
        rows["true"].append(boxes[:, 3:6])
        rows["gt_roi"].append(_gt_roi_sizes(model, stage_one, boxes, labels))
        rows["detection"].append(_match_detections(boxes, labels, det, model.classes))
        rows["stretched"].append(_gt_roi_sizes(model, stretched, boxes, labels))
    if not rows["cls"]:
        raise ValueError(f"{ds}: no labelled object that the camera's view leaves whole")
    return {k: np.concatenate(v) for k, v in rows.items()}


def _stats(true: np.ndarray, pred: np.ndarray) -> dict:
    ok = np.isfinite(pred)
    t, p = true[ok], pred[ok]
    if not len(t):
        return {"n": 0}
    corr = float(np.corrcoef(t, p)[0, 1]) if len(t) > 2 and t.std() > 0 and p.std() > 0 else math.nan
    return {
        "n": int(len(t)),
        "true_mean": float(t.mean()),
        "true_std": float(t.std()),
        "pred_mean": float(p.mean()),
        "pred_std": float(p.std()),
        "corr": corr,
    }


def summarize_sizes(rows: dict, classes=None) -> dict:
    """{class: {depth bin, "0-30" or "0-80": {"gt_roi"/"detection": {"length"/"width":
    stats}, "stretch_ratio": mean, "n": count}}} from :func:`collect_sizes`."""
    classes = list(classes) if classes is not None else sorted(set(rows["cls"]))
    out = {}
    for c in classes:
        cells = {}
        for lo, hi in SUMMARY_BINS:
            sel = (rows["cls"] == c) & (rows["depth"] >= lo) & (rows["depth"] < hi)
            cell = {"n": int(sel.sum())}
            if sel.any():
                for source in ("gt_roi", "detection"):
                    cell[source] = {
                        axis: _stats(rows["true"][sel, k], rows[source][sel, k])
                        for k, axis in ((0, "length"), (1, "width"))
                    }
                ratio = rows["stretched"][sel, 0] / rows["gt_roi"][sel, 0]
                cell["stretch_ratio"] = float(np.mean(ratio))
            cells[_bin_name(lo, hi)] = cell
        out[c] = cells
    return out


def diagnose_size(ckpt, dataset, *, split="val", frame_ids=None, progress=True) -> dict:
    """The size diagnostic of a checkpoint (file or dict) on a split of a
    KITTI-layout dataset: :func:`summarize_sizes` of :func:`collect_sizes`."""
    from rote.models.detectors import load_model

    model = load_model(ckpt)
    return summarize_sizes(
        collect_sizes(model, dataset, split=split, frame_ids=frame_ids, progress=progress), model.classes
    )


def format_size_table(summary: dict, title: str = "") -> str:
    """A Markdown table of :func:`summarize_sizes`: per class and depth bin,
    objects, true / predicted length (mean +- std, correlation) with the
    true box as RoI and of matched detections, and the stretch ratio."""
    lines = [f"**{title}**", ""] if title else []
    lines += [
        "| class | depth (m) | objects | true length | gt-RoI length (corr) | detection length (corr) "
        f"| true width | gt-RoI width (corr) | stretch x{STRETCH:.1f} |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def ms(s, pred=True):
        if not s or s.get("n", 0) == 0:
            return "-"
        m, d = (s["pred_mean"], s["pred_std"]) if pred else (s["true_mean"], s["true_std"])
        text = f"{m:.2f} +- {d:.2f}"
        if pred:
            corr = "n/a" if math.isnan(s["corr"]) else f"{s['corr']:.2f}"
            text += f" ({corr}, n {s['n']})" if s["n"] else ""
        return text

    for c, cells in summary.items():
        for b, cell in cells.items():
            if not cell["n"]:
                continue
            g, dt = cell["gt_roi"], cell["detection"]
            lines.append(
                f"| {c} | {b} | {cell['n']} | {ms(g['length'], False)} | {ms(g['length'])} | "
                f"{ms(dt['length'])} | {ms(g['width'], False)} | {ms(g['width'])} | "
                f"{cell['stretch_ratio']:.3f} |"
            )
    return "\n".join(lines)


__all__ = [
    "DEPTH_BINS",
    "STRETCH",
    "SUMMARY_BINS",
    "collect_sizes",
    "diagnose_size",
    "format_size_table",
    "summarize_sizes",
]
