""":func:`refine` over a dataset: FB-F (:mod:`.fbf`) on every scan, in
chunks on a process pool or a Ray cluster, then PO-F (:mod:`.pof`) over the
whole set and the report (:mod:`.report`). Its settings are a
:class:`RefineOptions`, checked once.

The steps of :func:`refine`: check the scans are there (:func:`_check_scans`),
run the per-scan work in chunks (:class:`ChunkJob`, :func:`_run_chunks`;
finished chunks are kept in a work folder named by :func:`_digest`, so a rerun
resumes), put the chunks together (:func:`_gather`), choose the scans that get
pseudo-labels (:func:`_scans_out`), the filters (:func:`_filters`), the report
(:func:`_report`) and the pseudo-labels themselves.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rote.data.detections import check_detections, frame_key, select_boxes
from rote.geometry.boxes import as_lidar_boxes
from rote.method.refine.fbf import ASSIGNMENTS, as_percentile, as_threshold, fb_stats
from rote.method.refine.pof import CAP_RULES, OLD_CAP_RULES, as_nonnegative_number, caps_lookup, class_caps, topk_mask
from rote.method.refine.report import (
    GroundTruth,
    PseudoLabels,
    RefineReport,
    match_candidates,
    pseudo_label_quality,
)
from rote.utils.checks import as_choice
from rote.utils.deprecation import renamed_value

__all__ = ["ORDERS", "MISSING", "RefineOptions", "refine"]

ORDERS = ("independent", "sequential")
OLD_ORDERS = {"reference": "independent"}  # deprecated names
MISSING = ("drop", "keep", "error")


# --------------------------------------------------------------------------- the settings


@dataclass(frozen=True)
class RefineOptions:
    """The settings of :func:`refine` (each is described there), checked when
    made: ``refine(dets, ds, options=RefineOptions(beta=0.5))`` is
    ``refine(dets, ds, beta=0.5)``. `percentile`, `threshold` and `beta` are
    kept as floats, `fbf` and `pof` as bools, `ppscore_dir` as a str."""

    fbf: bool = True
    pof: bool = True
    beta: float = 0.333
    percentile: float = 20
    threshold: float = 0.5
    order: str = "independent"
    assignment: str = "all"
    caps: Mapping | None = None
    source_counts: Mapping | None = None
    source_scenes: float | None = None
    cap_rule: str = "top-k"
    ppscore_dir: str = "ppscore"
    missing_ppscore: str = "drop"
    metric: str = "3d"
    workers: int | None = None
    backend: str | None = None
    address: str | None = None
    chunk_size: int = 250
    work_dir: str | os.PathLike | None = None
    num_threads: int | None = None
    progress: bool = True

    def __post_init__(self):
        # Frozen: the normalised values are set through object.__setattr__.
        def put(name, value):
            object.__setattr__(self, name, value)

        put("percentile", as_percentile(self.percentile))
        put("threshold", as_threshold(self.threshold))
        put("order", renamed_value(self.order, OLD_ORDERS, "order"))
        put("cap_rule", renamed_value(self.cap_rule, OLD_CAP_RULES, "cap_rule"))
        as_choice(self.order, ORDERS, "order")
        as_choice(self.assignment, ASSIGNMENTS, "assignment")
        as_choice(self.cap_rule, CAP_RULES, "cap_rule")
        as_choice(self.missing_ppscore, MISSING, "missing_ppscore")
        as_choice(self.metric, ("3d", "bev"), "metric")
        put("beta", as_nonnegative_number(self.beta, "beta"))
        if self.caps is not None:
            caps_lookup(self.caps)
        size = self.chunk_size
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or size < 1:
            raise ValueError(f"chunk_size must be a positive integer, got {size!r}")
        if not str(self.ppscore_dir) or Path(str(self.ppscore_dir)).name != str(self.ppscore_dir):
            raise ValueError(f"ppscore_dir must be a folder name inside the dataset, got {self.ppscore_dir!r}")
        put("ppscore_dir", str(self.ppscore_dir))
        put("fbf", bool(self.fbf))
        put("pof", bool(self.pof))

    def settings(self) -> dict:
        """The method's settings as :attr:`RefineReport.settings` records them."""
        caps, counts, scenes = self.caps, self.source_counts, self.source_scenes
        return {
            "fbf": self.fbf,
            "pof": self.pof,
            "beta": float(self.beta),
            "percentile": self.percentile,
            "threshold": self.threshold,
            "order": self.order,
            "assignment": self.assignment,
            "cap_rule": self.cap_rule,
            "missing_ppscore": self.missing_ppscore,
            "ppscore_dir": self.ppscore_dir,
            "metric": self.metric,
            "caps": None if caps is None else {str(k): int(v) for k, v in caps.items()},
            "source_counts": None if counts is None else {str(k): float(v) for k, v in dict(counts).items()},
            "source_scenes": None if scenes is None else float(scenes),
        }


OPTION_NAMES = tuple(f.name for f in dataclasses.fields(RefineOptions))


# --------------------------------------------------------------------------- the per-scan job


@dataclass(frozen=True)
class ChunkJob:
    """The per-scan work of :func:`refine` -- FB-F percentiles and the
    candidate ground-truth matches -- for one chunk of scans:
    ``job(key, frames, boxes, scores, names, out)`` is a batch task's function.

    The settings travel with every task (a few hundred bytes beside the
    chunk's boxes), so no process-pool initializer and no worker state is
    needed; the only thing a worker keeps is the opened dataset
    (:func:`_open_dataset`)."""

    root: str
    ppscore_dir: str
    percentile: float
    assignment: str
    fbf: bool
    metric: str
    threads: int | None

    def __call__(self, key: str, frames: list, boxes: list, scores: list, names: list, out: str | None):
        ds = _open_dataset(self.root)
        pcts, npts, missing, gt_names, gt_scan, pairs, has_gt = [], [], [], [], [], [], []
        box_off = 0
        gt_off = 0
        for i, (fid, b, s, n) in enumerate(zip(frames, boxes, scores, names)):
            p, c, miss, gt = self.scan(ds, fid, b, s, n)
            pcts.append(p)
            npts.append(c)
            missing.append(miss)
            has_gt.append(gt is not None)
            if gt is not None:
                g, pr = gt
                gt_names.append(g)
                gt_scan.append(np.full(len(g), i, np.int64))
                if len(pr):
                    pr = pr.copy()
                    pr[:, 0] += box_off
                    pr[:, 1] += gt_off
                    pairs.append(pr)
                gt_off += len(g)
            box_off += len(b)
        res = {
            "pct": np.concatenate(pcts) if pcts else np.zeros(0),
            "npts": np.concatenate(npts) if npts else np.zeros(0, np.int64),
            "missing": np.array(missing, bool),
            "has_gt": np.array(has_gt, bool),
            "gt_name": np.concatenate(gt_names) if gt_names else np.zeros(0, "<U10"),
            "gt_scan": np.concatenate(gt_scan) if gt_scan else np.zeros(0, np.int64),
            "pairs": np.concatenate(pairs) if pairs else np.zeros((0, 3)),
        }
        if out is None:
            return res
        _save_chunk(res, out)
        return None

    def scan(self, ds, fid: str, boxes: np.ndarray, scores: np.ndarray, names: np.ndarray):
        """One scan: (percentiles (B,), points per box (B,), whether its
        PP-score file is missing, None or (ground-truth names, candidate matches))."""
        from rote.data.kitti import read_ppscore
        from rote.utils.checks import as_points, as_threads

        nb = len(boxes)
        pct = np.full(nb, np.nan)
        npts = np.zeros(nb, np.int64)
        missing = False
        if self.fbf:
            path = ds.path(self.ppscore_dir, fid)
            if not path.is_file():
                missing = True
            else:
                pts = as_points(ds.points(fid), str(ds.path("velodyne", fid)))
                tau = read_ppscore(path, len(pts)).astype(np.float64)
                if nb:
                    order = np.argsort(-scores, kind="stable")
                    b = as_lidar_boxes(boxes[order])
                    p, n_in = fb_stats(pts, tau, b, self.percentile, self.assignment, as_threads(self.threads))
                    pct[order] = p
                    npts[order] = n_in
        gt = None
        if ds.path("label_2", fid).is_file():
            gt_boxes, gt_names = ds.boxes(fid)
            gt_names = np.asarray(gt_names).astype(str)
            gt = (gt_names, match_candidates(boxes, names, gt_boxes, gt_names, self.metric))
        return pct, npts, missing, gt


# Opening a KittiDataset lists its velodyne/ folder: once per chunk, that would cost time quadratic in the
# number of scans, so a worker opens the dataset once. The chunks use only its path-based readers (never the
# listing), so the cached dataset reads what a freshly opened one would.
@functools.lru_cache(maxsize=1)
def _open_dataset(root: str):
    from rote.data import KittiDataset

    return KittiDataset(root)


def _save_chunk(res: dict, out: str) -> None:
    from rote.utils.atomic import atomic_write_bytes

    buf = io.BytesIO()
    np.savez(buf, **res)
    atomic_write_bytes(out, buf.getvalue())


def _load_chunk(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as exc:
        raise ValueError(
            f"{path}: unreadable partial result ({type(exc).__name__}: {exc}); delete it to redo its scans"
        ) from None


def _digest(frames, boxes, scores, names, settings: dict) -> str:
    h = hashlib.sha256(json.dumps(settings, sort_keys=True).encode())
    for f, b, s, n in zip(frames, boxes, scores, names):
        h.update(f.encode())
        h.update(np.ascontiguousarray(b, np.float64).tobytes())
        h.update(np.ascontiguousarray(s, np.float64).tobytes())
        h.update("\x00".join(n.tolist()).encode())
    return h.hexdigest()[:16]


# --------------------------------------------------------------------------- the steps of refine()


@dataclass
class _Boxes:
    """The detections as arrays: per scan (`frames`, `boxes`, `scores`,
    `names`, `counts`, `offsets` into the concatenation) and concatenated."""

    frames: list
    boxes: list
    scores: list
    names: list
    counts: np.ndarray
    offsets: np.ndarray
    box_scan: np.ndarray
    all_scores: np.ndarray
    all_names: np.ndarray
    lower: np.ndarray

    @classmethod
    def of(cls, dets: list, frames: list) -> _Boxes:
        boxes = [np.asarray(d["boxes_lidar"], np.float64).reshape(-1, 7) for d in dets]
        scores = [np.asarray(d["score"], np.float64).reshape(-1) for d in dets]
        names = [np.asarray(d["name"]).astype(str) for d in dets]
        counts = np.array([len(b) for b in boxes], np.int64)
        all_names = np.concatenate(names) if len(frames) else np.zeros(0, "<U10")
        return cls(
            frames=frames,
            boxes=boxes,
            scores=scores,
            names=names,
            counts=counts,
            offsets=np.concatenate([[0], np.cumsum(counts)]),
            box_scan=np.repeat(np.arange(len(frames)), counts),
            all_scores=np.concatenate(scores) if len(frames) else np.zeros(0),
            all_names=all_names,
            lower=np.char.lower(all_names) if len(all_names) else all_names,
        )

    def of_scan(self, mask: np.ndarray, i: int) -> np.ndarray:
        """The part of a mask over all boxes that belongs to scan `i`."""
        return mask[self.offsets[i] : self.offsets[i + 1]]


def _check_scans(ds, frames: list, opts: RefineOptions) -> None:
    """FB-F needs every scan's points and a PP-score folder."""
    absent = [f for f in frames if not ds.path("velodyne", f).is_file()]
    if absent and opts.fbf:
        raise ValueError(
            f"{len(absent)} scan(s) of the detections are not in {ds.data_dir} (first: {absent[0]}, "
            f"no {ds.path('velodyne', absent[0])})"
        )
    if opts.fbf and not ds.has(opts.ppscore_dir):
        raise FileNotFoundError(
            f"{ds.data_dir / opts.ppscore_dir} not found: FB-F needs PP-scores "
            f"(run `rote ppscore {ds.root}`), or refine with fbf=False"
        )


def _chunk_tasks(ds, bx: _Boxes, settings: dict, opts: RefineOptions):
    """(chunks: scan indices, the batch's tasks, the work folder or None)."""
    from rote.utils.parallel import Task

    n, size = len(bx.frames), opts.chunk_size
    chunks = [list(range(i, min(i + size, n))) for i in range(0, n, size)]
    work = None
    if opts.work_dir is not None:
        job = {k: settings[k] for k in ("fbf", "percentile", "assignment", "ppscore_dir", "metric")}
        job["dataset"] = str(Path(ds.data_dir).resolve())
        job["chunk_size"] = int(size)
        work = Path(opts.work_dir) / _digest(bx.frames, bx.boxes, bx.scores, bx.names, job)
        work.mkdir(parents=True, exist_ok=True)
    tasks = []
    for ci, idx in enumerate(chunks):
        out = None if work is None else str(work / f"chunk_{ci:06d}.npz")
        parts = [[getattr(bx, a)[i] for i in idx] for a in ("frames", "boxes", "scores", "names")]
        tasks.append(Task(f"chunk {ci}", (f"chunk {ci}", *parts, out), [out] if out else ()))
    return chunks, tasks, work


def _run_chunks(ds, bx: _Boxes, tasks: list, work, opts: RefineOptions):
    """Run the chunks: (the batch's result, each task's chunk result, seconds)."""
    from rote.utils.parallel import BatchError, run_batch

    workers = opts.workers
    if workers is None and opts.backend is None:
        workers = 1 if len(tasks) <= 1 else (os.cpu_count() or 1)
    # One thread per scan call: a scan's point-in-box pass is too small for a
    # parallel region to pay off (parallelism comes from the workers).
    threads = 1 if opts.num_threads is None else opts.num_threads
    job = ChunkJob(
        str(ds.root.resolve()), opts.ppscore_dir, opts.percentile, opts.assignment, opts.fbf, opts.metric, threads
    )
    frames = bx.frames
    tq = time.perf_counter()
    try:
        res = run_batch(
            job,
            tasks,
            workers=workers,
            backend=opts.backend,
            backend_options={"address": opts.address} if opts.address else None,
            desc="refine",
            progress=opts.progress,
            inputs=[ds.path("velodyne", frames[0]), ds.data_dir / opts.ppscore_dir] if opts.fbf and frames else [],
        )
    except BatchError as exc:
        cause = exc.cause
        where = f"; {work} keeps the finished chunks, rerun to resume" if work is not None else ""
        if isinstance(cause, (ValueError, FileNotFoundError)):
            raise type(cause)(f"{cause}{where}") from exc
        raise
    results = {t.key: _load_chunk(Path(t.outputs[0])) if t.outputs else res.results[t.key] for t in tasks}
    return res, results, time.perf_counter() - tq


def _gather(chunks: list, tasks: list, results: dict, offsets: np.ndarray):
    """The chunks' results put together: (percentiles (B,), PP-scores
    missing (S,), the ground truth with indices over all boxes and objects)."""

    def cat(key, empty):
        parts = [results[t.key][key] for t in tasks]
        return np.concatenate(parts) if parts else empty

    gt_names, gt_scan, pairs = [], [], []
    gt_off = 0
    for ci, t in enumerate(tasks):
        r = results[t.key]
        first_scan = chunks[ci][0]
        gt_names.append(r["gt_name"].astype(str))
        gt_scan.append(r["gt_scan"] + first_scan)
        if len(r["pairs"]):
            p = r["pairs"].copy()
            p[:, 0] += offsets[first_scan]
            p[:, 1] += gt_off
            pairs.append(p)
        gt_off += len(r["gt_name"])
    truth = GroundTruth(
        names=np.concatenate(gt_names) if gt_names else np.zeros(0, "<U10"),
        scan=np.concatenate(gt_scan) if gt_scan else np.zeros(0, np.int64),
        has_gt=cat("has_gt", np.zeros(0, bool)),
        pairs=np.concatenate(pairs) if pairs else np.zeros((0, 3)),
    )
    return cat("pct", np.zeros(0)), cat("missing", np.zeros(0, bool)), truth


def _scans_out(ds, frames: list, missing: np.ndarray, opts: RefineOptions):
    """(the scans without PP-scores, bool (S,): the scans that get pseudo-labels)."""
    no_pp = [frames[i] for i in np.flatnonzero(missing)]
    if opts.fbf and no_pp:
        if len(no_pp) == len(frames):
            raise FileNotFoundError(
                f"none of the {len(frames)} scans has PP-scores in {ds.data_dir / opts.ppscore_dir} "
                f"(first expected: {ds.path(opts.ppscore_dir, frames[0])}); run `rote ppscore {ds.root}`"
            )
        if opts.missing_ppscore == "error":
            raise ValueError(
                f"{len(no_pp)} of {len(frames)} scans have no PP-score file (first: "
                f"{ds.path(opts.ppscore_dir, no_pp[0])}); use missing_ppscore='drop' or 'keep'"
            )
    scan_out = ~missing if (opts.fbf and opts.missing_ppscore == "drop") else np.ones(len(frames), bool)
    return no_pp, scan_out


def _filters(bx: _Boxes, pct: np.ndarray, missing: np.ndarray, scan_out: np.ndarray, opts: RefineOptions):
    """FB-F and PO-F over all boxes: (the stages' masks: ``input``, [``fbf``],
    [``pof``], ``final``; the masks of the decisions: ``fbf``, ``pof``; the caps)."""
    box_in = scan_out[bx.box_scan]
    if opts.fbf:
        fb_keep = ~np.isnan(pct) & (pct <= opts.threshold)
        fb_keep |= missing[bx.box_scan]  # only reached with missing_ppscore="keep" (or their scans are out)
    else:
        fb_keep = np.ones(len(bx.all_scores), bool)
    fb_keep &= box_in

    n_target = int(scan_out.sum())
    if opts.caps is None:
        caps_used = class_caps(opts.source_counts, opts.source_scenes, n_target, opts.beta)
    else:
        caps_used = {str(k): int(v) for k, v in opts.caps.items()}
    caps_by_cls = caps_lookup(caps_used)
    if opts.pof:
        po_alone = topk_mask(bx.all_scores, bx.lower, box_in, caps_by_cls, opts.cap_rule)
        if opts.order == "independent":
            po_keep = po_alone
        else:
            po_keep = topk_mask(bx.all_scores, bx.lower, fb_keep, caps_by_cls, opts.cap_rule)
        final = fb_keep & po_keep
    else:
        po_alone = box_in.copy()
        final = fb_keep.copy()

    stages = {"input": box_in, "final": final}
    if opts.fbf:
        stages["fbf"] = fb_keep
    if opts.pof:
        stages["pof"] = po_alone
    return stages, {"fbf": fb_keep, "pof": po_alone, "final": final}, caps_used


def _report(bx: _Boxes, stages: dict, pct, missing, truth: GroundTruth, scan_out, opts: RefineOptions) -> dict:
    """The report's per-class counts, boxes without points, quality and labelled scans."""
    box_in, names = stages["input"], bx.all_names
    classes = sorted(set(names[box_in].tolist()))
    counts = {c: {st: int((m & (names == c)).sum()) for st, m in stages.items()} for c in classes}
    no_points = (
        {c: int((box_in & (names == c) & np.isnan(pct) & ~missing[bx.box_scan]).sum()) for c in classes}
        if opts.fbf
        else {}
    )
    quality = None
    gt_scans = int((truth.has_gt & scan_out).sum())
    if gt_scans:
        quality = pseudo_label_quality(
            stages,
            classes,
            truth,
            names=names,
            lower=bx.lower,
            scores=bx.all_scores,
            box_scan=bx.box_scan,
            box_in=box_in,
            scan_out=scan_out,
        )
    return {"counts": counts, "no_points": no_points, "quality": quality, "gt_scans": gt_scans}


# --------------------------------------------------------------------------- refine()


def refine(detections, dataset, *, options: RefineOptions | None = None, **settings) -> PseudoLabels:
    """Refine detections on target scans into pseudo-labels (FB-F, PO-F).

    `detections`: per-scan dicts (OpenPCDet ``result.pkl`` layout) or a path
    for :func:`rote.data.detections.load_detections`. `dataset`: a KITTI-layout folder (or
    :class:`rote.data.KittiDataset`) holding ``velodyne/`` and the
    PP-scores ``<ppscore_dir>/NNNNNN.npy`` of ``rote ppscore``; with
    ``label_2/`` the report also gives precision and recall.

    The settings, as keyword arguments or as `options` (a
    :class:`RefineOptions`; keyword arguments given too replace its values):

    * `fbf`, `percentile`, `threshold`, `assignment`: FB-F (:func:`fb_filter`);
      boxes of a scan are ranked by score for ``assignment="first"``.
    * `pof`, `beta`, `source_counts`, `source_scenes`: PO-F caps
      (:func:`class_caps`; KITTI's statistics by default; N_scenes^T = the
      scans that get pseudo-labels), or explicit `caps`; `cap_rule` as in
      :func:`po_filter`.
    * `order`: ``"independent"`` (the authors' code; ``"reference"`` is its
      old name) -- PO-F ranks all detections, and a box is kept iff it
      passes both PO-F and FB-F;
      ``"sequential"`` -- PO-F ranks only the boxes FB-F kept.
    * `missing_ppscore`: a scan without a PP-score file (e.g. one the
      PP-score job dropped for lack of traversals) is left out of the
      pseudo-labels (``"drop"``, the authors' behaviour), kept with FB-F
      skipped (``"keep"``) or an error (``"error"``). If no scan has one,
      it is always an error.
    * `ppscore_dir` (default ``"ppscore"``), `metric` (``"3d"`` or ``"bev"``,
      the IoU of the quality report), `num_threads` (per scan; default 1).
    * `workers`, `backend` (``"serial"``, ``"process"``, ``"ray"``), `address`
      (a Ray cluster; default a local Ray instance): where FB-F runs;
      `chunk_size` scans per task. With `work_dir`, finished chunks are kept
      there (atomic writes) and a rerun after a crash redoes only the
      unfinished ones. `progress`: a progress bar.

    Returns :class:`PseudoLabels` (a list of per-scan dicts, every per-box
    field filtered, other keys untouched) with a :class:`RefineReport`.
    """
    from rote.data import KittiDataset
    from rote.data.detections import load_detections

    t0 = time.perf_counter()
    for name in settings:
        if name not in OPTION_NAMES:
            raise TypeError(f"refine() got an unexpected keyword argument {name!r}")
    if options is not None and not isinstance(options, RefineOptions):
        raise TypeError(f"options must be a RefineOptions, got {type(options).__name__}")
    if isinstance(detections, (str, os.PathLike)):
        detections = load_detections(detections)
    dets = check_detections(detections)
    opts = RefineOptions(**settings) if options is None else dataclasses.replace(options, **settings)
    ds = dataset if isinstance(dataset, KittiDataset) else KittiDataset(dataset)

    frames = [frame_key(d["frame_id"]) for d in dets]
    _check_scans(ds, frames, opts)
    bx = _Boxes.of(dets, frames)
    method = opts.settings()
    chunks, tasks, work = _chunk_tasks(ds, bx, method, opts)
    res, results, t_scan = _run_chunks(ds, bx, tasks, work, opts)
    pct, missing, truth = _gather(chunks, tasks, results, bx.offsets)
    no_pp, scan_out = _scans_out(ds, frames, missing, opts)
    stages, kept, caps_used = _filters(bx, pct, missing, scan_out, opts)
    parts = _report(bx, stages, pct, missing, truth, scan_out, opts)

    out = [select_boxes(d, bx.of_scan(kept["final"], i)) for i, d in enumerate(dets) if scan_out[i]]
    decisions = [
        {"frame_id": d["frame_id"], **{k: bx.of_scan(m, i).copy() for k, m in kept.items()}} for i, d in enumerate(dets)
    ]
    report = RefineReport(
        settings=method,
        scans=len(frames),
        scans_out=int(scan_out.sum()),
        scans_without_ppscore=no_pp,
        caps={k: int(v) for k, v in caps_used.items()},
        **parts,
        seconds=time.perf_counter() - t0,
        timings={"scans_s": t_scan},
    )
    if work is not None:
        report.timings["chunks_resumed"] = len(res.skipped)
        report.timings["chunks_computed"] = len(res.ran)
    if res.nodes:  # the Ray nodes the chunks ran on
        report.timings["ray_nodes"] = len(set(res.nodes.values()))
    return PseudoLabels(out, report, decisions)
