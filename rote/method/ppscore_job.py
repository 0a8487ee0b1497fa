"""The PP-score job: a PP-score for every point of every scan of a dataset,
computed against the *other* traversals of the same place (docs/method.md §1-2).

Three modes:

* ``authors`` -- the neighbour scans exactly as the authors' Lyft or
  Ithaca365 code picks them (:mod:`rote.method.authors_format`), re-aggregated for
  each scan; neighbours counted within r, as their code counts.
* ``window`` (called ``reference`` before; that name still works) --
  rote's per-scan rule: every other traversal whose nearest pose lies
  within `match_distance` (3 m, 2-D) contributes its frames from that
  nearest pose onwards, one every `step` (2 m) of distance travelled over
  `horizon` (70 m) ahead, each frame once, full 360 degrees, brought into
  the scan's frame; a neighbour index is built per scan. It differs from
  the authors' selection (straight-line distances, independent slots that
  can repeat a frame, ego instead of sensor positions, no drop of
  traversals that stop short of 70 m): see docs/data-import.md.
* ``map`` (default) -- each traversal's frames are brought into world
  coordinates once, over the whole route, as one column of a single
  :class:`rote.TraversalIndex`; every scan is moved into world coordinates
  and counted against it, and the entropy uses the columns of the other
  traversals that pass within `match_distance` of it (never its own).
  Scans run in parallel threads. Faster (2.5x on the built-in world); it
  differs from the reference in which frames are counted: all of
  each traversal's frames (also those behind the scan and farther than the
  horizon), not the 0-70 m ahead, so the counts are larger and far or
  backward-facing places are covered better. A dataset whose traversals
  hold more than ``MAP_POINTS`` points is scored in tiles of scan positions,
  each against a map of only the points near its scans: the same scores,
  with the memory of a tile rather than of the whole dataset.

Scans with fewer than 2 usable other traversals get no score (they are
listed as dropped), as in the reference code. Outputs:
``<root>/<output>/NNNNNN.npy`` (float32, the scan's point order),
``params.json`` (settings; a rerun with other settings is refused) and,
where ``point_labels`` exist, ``report.json`` with AUROCs of 1 - tau.
"""

from __future__ import annotations

import json
import os
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rote.data import KittiDataset
from rote.data.kitti import POINT_CLASS_IDS
from rote.eval.auroc import auroc
from rote.geometry import ppscore as pp
from rote.utils.atomic import atomic_save_npy, atomic_write_text
from rote.utils.deprecation import renamed_value
from rote.utils.lockfile import folder_lock
from rote.utils.parallel import Task, run_batch

# "window" was called "reference" before the authors' own rule came in as
# "authors"; "reference" is still accepted (deprecated) and means "window".
MODES = ("map", "window", "reference", "authors")


@dataclass
class ScanPlan:
    frame_id: str
    traversal: int
    others: list  # usable other traversals
    anchors: dict  # traversal -> index of its pose nearest to the scan


@dataclass
class JobResult:
    output: Path
    mode: str
    scored: list  # frame ids with a score file (new or resumed)
    computed: list  # frame ids computed by this run
    dropped: list  # frame ids with fewer than 2 usable other traversals
    seconds: float
    timings: dict = field(default_factory=dict)
    report: dict | None = None
    nodes: dict = field(default_factory=dict)  # frame id -> Ray node id of the scans computed on Ray


class _Context:
    """What a job needs about its dataset: frames, poses, traversal layout."""

    def __init__(self, ds: KittiDataset, match_distance: float):
        travs = ds.traversals
        if travs is None:
            raise FileNotFoundError(
                f"{ds.root} has no traversals.json: the PP-score job needs to know which scans "
                "form each traversal (see rote.data.write_traversals)"
            )
        if len(travs) < 3:
            raise ValueError(
                f"{ds.root} has {len(travs)} traversal(s); PP-scores compare a scan with at least 2 "
                "other traversals of the same place, so the dataset needs at least 3"
            )
        self.ds = ds
        self.travs = travs
        missing = [f for f in travs.frames if not ds.path("velodyne", f).is_file()]
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} scan(s) of traversals.json have no velodyne file "
                f"(first: {ds.path('velodyne', missing[0])})"
            )
        missing = [f for f in travs.frames if not ds.path("poses", f).is_file()]
        if missing:
            raise FileNotFoundError(
                f"{len(missing)} scan(s) have no pose (first: {ds.path('poses', missing[0])}); "
                "the PP-score job needs poses/NNNNNN.txt for every scan of traversals.json"
            )
        self.poses = {f: ds.pose(f) for f in travs.frames}
        self.xy = [np.array([self.poses[f][:2, 3] for f in t.frames]).reshape(-1, 2) for t in travs]
        # Distance travelled along each traversal (for the reference rule).
        self.travelled = [
            np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]) for p in self.xy
        ]
        self.match_distance = match_distance
        self.bounds = None  # frame id -> world x-y bounds of its points, for map mode's tiles

    def plan(self, frame_id: str) -> ScanPlan:
        t, _ = self.travs.locate(frame_id)
        q = self.poses[frame_id][:2, 3]
        others, anchors = [], {}
        for u, xy in enumerate(self.xy):
            if u == t or not len(xy):
                continue
            d = np.linalg.norm(xy - q, axis=1)
            j = int(np.argmin(d))
            if d[j] <= self.match_distance:
                others.append(u)
                anchors[u] = j
        return ScanPlan(frame_id, t, others, anchors)


def _check_settings(out: Path, params: dict) -> None:
    path = out / "params.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old != params:
            diff = ", ".join(f"{k}: {old.get(k)!r} -> {params[k]!r}" for k in params if old.get(k) != params[k])
            raise ValueError(
                f"{out} holds PP-scores made with other settings ({diff}); "
                "delete it or write elsewhere with --output NAME"
            )
    else:
        atomic_write_text(path, json.dumps(params, indent=1) + "\n")


def run_ppscore_job(
    root,
    *,
    mode: str = "map",
    radius: float = 0.3,
    split: str | None = None,
    frames=None,
    output: str = "ppscore",
    match_distance: float = 3.0,
    horizon: float = 70.0,
    step: float = 2.0,
    workers: int | None = None,
    num_threads: int | None = None,
    progress: bool = True,
    report: bool = True,
    backend: str | None = None,
    backend_options: dict | None = None,
    rule: str = "auto",
    radius_rule: str | None = None,
    neighbours=None,
) -> JobResult:
    """Compute and store the PP-scores of the scans of `root` (all scans in
    traversals.json, or those of ImageSets/`split`, or the frame ids in
    `frames`). Every traversal of the dataset serves as history, whatever
    the selection. Resumable: scans with a score file are skipped.

    Reference mode runs its scans on a batch backend (`backend`: process
    pool by default, ``"ray"`` for a Ray cluster whose workers see the
    dataset at the same path, ``"serial"``); map mode shares one in-memory
    index between threads of this process and takes no backend."""
    mode, radius_rule = _checked_mode(mode, radius_rule, backend, backend_options)
    radius, match_distance, horizon, step = _checked_sizes(radius, match_distance, horizon, step, num_threads, output)
    t0 = time.perf_counter()
    ds = KittiDataset(root, split)
    ctx = _Context(ds, match_distance)
    frames = _selected_frames(ds, ctx, frames, split)
    if mode == "authors":
        from rote.method.authors_format import pick_rule

        rule = pick_rule(ctx.travs, rule)
    job = _Job(
        ctx=ctx,
        frames=frames,
        out=ds.data_dir / output,
        split=split,
        mode=mode,
        radius=radius,
        radius_rule=radius_rule,
        match_distance=match_distance,
        horizon=horizon,
        step=step,
        workers=workers,
        num_threads=num_threads,
        progress=progress,
        backend=backend,
        backend_options=backend_options,
        rule=rule,
        neighbours=neighbours,
        started=t0,
    )
    # One run at a time per output folder (a second one is refused).
    with folder_lock(job.out):
        _check_settings(job.out, job.params())
        if mode == "authors":
            result = _run_authors_mode(job)
        else:
            if radius_rule == "le":
                from rote.method.authors_format import effective_radius

                job.radius = effective_radius(job.radius, "le")
            result = _run_scans(job)
        if report and ds.has("point_labels"):
            _write_report(result, ds, output, job.radius)
        return result


@dataclass
class _Job:
    """A PP-score job's checked settings and its dataset."""

    ctx: _Context
    frames: list  # frame ids to score
    out: Path  # the output folder inside the dataset
    split: str | None
    mode: str  # "map", "window" or "authors"
    radius: float
    radius_rule: str
    match_distance: float
    horizon: float
    step: float
    workers: int | None
    num_threads: int | None
    progress: bool
    backend: str | None
    backend_options: dict | None
    rule: str
    neighbours: object
    started: float  # time.perf_counter() when the job started

    def params(self) -> dict:
        """The settings that params.json records (a rerun with others is refused)."""
        params = {"mode": self.mode, "radius": self.radius, "match_distance": self.match_distance}
        if self.mode == "window":
            params.update(horizon=self.horizon, step=self.step)
        if self.radius_rule != "lt":
            params.update(radius_rule=self.radius_rule)
        if self.mode == "authors":
            params.update(rule=self.rule, neighbours=None if self.neighbours is None else str(self.neighbours))
        return params


def _run_authors_mode(job: _Job) -> JobResult:
    """Authors mode: the neighbour scans as the authors' code picks them (rote.method.authors_format)."""
    from rote.data.importers import read_neighbours
    from rote.method.authors_format import run_authors

    res, scored, dropped = run_authors(
        job.ctx,
        job.frames,
        job.out,
        rule=job.rule,
        radius=job.radius,
        radius_rule=job.radius_rule,
        match_distance=job.match_distance,
        workers=job.workers,
        num_threads=job.num_threads,
        neighbours=None if job.neighbours is None else read_neighbours(job.neighbours),
        progress=job.progress,
    )
    return JobResult(job.out, job.mode, scored, res.ran, dropped, time.perf_counter() - job.started)


def _run_scans(job: _Job) -> JobResult:
    """Map and window mode: plan every scan, drop those with fewer than 2
    other traversals near, and score the rest that have no score file yet."""
    plans = [job.ctx.plan(f) for f in job.frames]
    dropped = [p.frame_id for p in plans if len(p.others) < 2]
    usable = [p for p in plans if len(p.others) >= 2]
    if not usable:
        raise ValueError(
            f"no scan has 2 other traversals with a pose within {job.match_distance} m; are the poses of "
            "all traversals in one world frame (and is --match-distance large enough)?"
        )
    tasks = [Task(p.frame_id, (p,), [job.out / f"{p.frame_id}.npy"]) for p in usable]
    timings = {}
    todo = [t for t in tasks if not t.done()]
    if job.mode == "map":
        if todo:
            res = _run_map(
                job.ctx, tasks, todo, job.out, job.radius, job.workers, job.num_threads, job.progress, timings
            )
        else:
            res = run_batch(lambda p: 0, tasks, workers=1, progress=False)
    else:
        res = _run_window(job, tasks, todo, timings)
    scored = [t.key for t in tasks]
    seconds = time.perf_counter() - job.started
    return JobResult(job.out, job.mode, scored, res.ran, dropped, seconds, timings, nodes=res.nodes)


def _run_window(job: _Job, tasks: list, todo: list, timings: dict):
    """Window mode: each scan on a batch backend, against frames re-aggregated for it."""
    ds = job.ctx.ds
    workers = job.workers
    if workers is None and job.backend != "ray":  # Ray sizes itself: one worker per CPU of the cluster
        workers = os.cpu_count() or 1
    num_threads = job.num_threads
    threads = num_threads if num_threads is not None else (1 if workers is None or workers > 1 else None)
    tq = time.perf_counter()
    # What a worker reads: checked on every node of a Ray cluster first.
    inputs = [ds.root / "traversals.json", job.out] + ([ds.path("velodyne", todo[0].key)] if todo else [])
    res = run_batch(
        _reference_task,
        tasks,
        workers=workers,
        initializer=_init_reference,
        initargs=(
            str(ds.root.resolve()),
            job.split,
            job.match_distance,
            job.radius,
            job.horizon,
            job.step,
            str(job.out.resolve()),
            threads,
        ),
        desc="ppscore (reference)",
        progress=job.progress,
        backend=job.backend,
        backend_options=job.backend_options,
        inputs=inputs,
    )
    timings["query_s"] = time.perf_counter() - tq
    return res


def _checked_mode(mode: str, radius_rule: str | None, backend, backend_options) -> tuple:
    """The mode by its current name ("reference" is "window") and the radius
    rule it defaults to; refuses a backend the mode cannot run on."""
    if mode not in MODES:
        raise ValueError(f"unknown PP-score mode {mode!r}; choose one of {', '.join(MODES)}")
    mode = renamed_value(mode, {"reference": "window"}, "PP-score mode")
    # The authors count neighbours within r (<= r), rote strictly inside (< r).
    radius_rule = radius_rule or ("le" if mode == "authors" else "lt")
    if mode == "authors" and (backend not in (None, "thread") or backend_options):
        raise ValueError("authors mode runs its scans on threads of this process; it takes no other backend")
    if mode == "map" and (backend not in (None, "thread") or backend_options):
        raise ValueError(
            "map mode runs in this process (one shared index, scans on threads); "
            "use --mode window to run on another backend such as a Ray cluster"
        )
    return mode, radius_rule


def _checked_sizes(radius, match_distance, horizon, step, num_threads, output) -> tuple:
    """(radius, match_distance, horizon, step) as checked floats; refuses a bad
    thread count or an output that is not a plain folder name."""
    from rote.utils.checks import as_radius, as_threads

    radius = as_radius(radius)
    match_distance = as_radius(match_distance, "match_distance")
    horizon = as_radius(horizon, "horizon")
    step = as_radius(step, "step")
    as_threads(num_threads)
    if not str(output) or Path(str(output)).name != str(output):
        raise ValueError(f"output must be a plain folder name inside the dataset, got {output!r}")
    return radius, match_distance, horizon, step


def _selected_frames(ds: KittiDataset, ctx: _Context, frames, split: str | None) -> list:
    """The frame ids to score: `frames` (each checked to be a scan of the
    selection and of traversals.json), else every scan of the selection
    that traversals.json holds."""
    known = set(ctx.travs.frames)
    if frames is not None:
        frames = [str(f) for f in frames]
        unknown = [f for f in frames if f not in known or f not in ds]
        if unknown:
            raise ValueError(
                f"{len(unknown)} requested frame(s) are not scans of the selection / traversals.json "
                f"(first: {unknown[0]})"
            )
    else:
        frames = [f for f in ds.frame_ids if f in known]
    if not frames:
        raise ValueError(f"no scan of split {split!r} is in traversals.json")
    return frames


def _write_report(result: JobResult, ds: KittiDataset, output: str, radius: float) -> None:
    """Attach the AUROC report of the scored scans to `result` and write it as report.json."""
    result.report = score_report(ds, result.scored, output=output)
    result.report.update(mode=result.mode, radius=radius, scans=len(result.scored), dropped=len(result.dropped))
    atomic_write_text(result.output / "report.json", json.dumps(result.report, indent=1) + "\n")


# --------------------------------------------------------------------------- map mode


def _to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    xyz = points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
    return xyz.astype(np.float32)


# Map mode holds every traversal's points at once up to this many (about
# 1.5 GB with the index). A larger dataset is scored tile by tile: a tile's
# map holds only the points that can be within the radius of its scans'
# points, so memory stays that of a tile however long the drives are, and
# the scores are the same.
MAP_POINTS = 60_000_000
MAP_TILE = 250.0  # metres: the side of a square tile of scan positions
# Consecutive scans of a drive see nearly the same cells of the map: counted
# in one call, their queries share each cell's trip from memory (measured
# ~10 % faster on 2 cores, docs/experiments/2026-12-22-map-mode-batches.md).
MAP_BATCH = 8


def _run_map(
    ctx: _Context,
    tasks: list,
    todo: list,
    out: Path,
    radius: float,
    workers,
    num_threads,
    progress: bool,
    timings: dict,
):
    """Score the scans of `todo` against the map (per tile when the dataset
    is large); returns the batch result of the scans computed."""
    from tqdm import tqdm

    from rote.utils.parallel import BatchResult

    # Scans in parallel threads, one core each (the C++ core releases the
    # GIL): no idle cores while a scan is read or saved.
    workers = (os.cpu_count() or 1) if workers is None else workers
    per_scan = 1 if num_threads is None else num_threads
    tiles = _map_tiles(ctx, [t.args[0] for t in todo], radius)
    res = BatchResult()
    timings.update(build_s=0.0, query_s=0.0, tiles=len(tiles))
    for region, plans in tqdm(tiles, desc="ppscore (map): tiles", unit="tile", disable=not progress or len(tiles) < 2):
        tb = time.perf_counter()
        index = _build_map(ctx, radius, num_threads, progress and len(tiles) < 2, region)
        timings["build_s"] += time.perf_counter() - tb

        def score(batch: list, index=index) -> dict:
            queries = [_to_world(ctx.ds.points(p.frame_id), ctx.poses[p.frame_id]) for p in batch]
            wanted = sorted(set().union(*(p.others for p in batch)))
            counts = index.counts(np.concatenate(queries), traversals=wanted, num_threads=per_scan)
            done, start = {}, 0
            for plan, q in zip(batch, queries):
                # The scan's own traversal (and any that never comes near) is
                # left out of the entropy (docs/method.md §1).
                tau = pp.entropy_score(np.ascontiguousarray(counts[start : start + len(q), plan.others]))
                atomic_save_npy(out / f"{plan.frame_id}.npy", tau.astype(np.float32))
                done[plan.frame_id] = len(tau)
                start += len(q)
            return done

        mine = {p.frame_id for p in plans}
        tq = time.perf_counter()
        part = run_batch(
            score,
            _scan_batches(sorted((t for t in todo if t.key in mine), key=lambda t: ctx.travs.locate(t.key))),
            workers=workers,
            backend="thread",
            desc="ppscore (map)",
            progress=progress and region is None,
        )
        timings["query_s"] += time.perf_counter() - tq
        for done in part.results.values():
            res.results.update(done)
        del index
    return res


def _scan_batches(tasks: list) -> list:
    """`tasks` (sorted by traversal and driving order) in runs of up to
    MAP_BATCH scans of one traversal, each run a Task whose argument is the
    list of their plans."""
    batches = []
    for t in tasks:
        plan = t.args[0]
        last = batches[-1] if batches else None
        if last is None or len(last) == MAP_BATCH or last[-1].args[0].traversal != plan.traversal:
            batches.append([t])
        else:
            last.append(t)
    return [Task(b[0].key, ([t.args[0] for t in b],), [o for t in b for o in t.outputs]) for b in batches]


def _map_tiles(ctx: _Context, plans: list, radius: float) -> list:
    """(region, plans) pairs: one with region None (the whole map) when the
    traversals hold at most MAP_POINTS points, else one per MAP_TILE square
    of scan positions, its region the world x-y bounds (xmin, ymin, xmax,
    ymax) of its scans' points widened by twice the radius."""
    total = sum(ctx.ds.num_points(f) or 0 for f in ctx.travs.frames)
    if total <= MAP_POINTS:
        return [(None, plans)]
    if ctx.bounds is None:
        ctx.bounds = {f: _world_bounds(ctx.ds.points(f), ctx.poses[f]) for f in ctx.travs.frames}
    cells = {}
    for p in plans:
        cell = tuple(np.floor(ctx.poses[p.frame_id][:2, 3] / MAP_TILE).astype(int).tolist())
        cells.setdefault(cell, []).append(p)
    tiles = []
    for group in cells.values():
        b = np.array([ctx.bounds[p.frame_id] for p in group])
        tiles.append((np.concatenate([b[:, :2].min(0) - 2 * radius, b[:, 2:].max(0) + 2 * radius]), group))
    return tiles


def _world_bounds(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(xmin, ymin, xmax, ymax) of a scan's points in world coordinates (its
    position for an empty scan). x and y only, column by column in float64
    (3x faster than a matmul of the whole cloud); without _to_world's float32
    rounding the bounds may differ from the scored points' by a float32
    step, far inside the tiles' margin of 2r."""
    if not len(points):
        return np.concatenate([pose[:2, 3], pose[:2, 3]]).astype(np.float64)
    cols = np.ascontiguousarray(points[:, :3].T, dtype=np.float64)
    x = pose[0, 0] * cols[0] + pose[0, 1] * cols[1] + pose[0, 2] * cols[2]
    y = pose[1, 0] * cols[0] + pose[1, 1] * cols[1] + pose[1, 2] * cols[2]
    return np.array([x.min(), y.min(), x.max(), y.max()]) + np.tile(pose[:2, 3], 2)


def _build_map(ctx: _Context, radius: float, num_threads, progress: bool, region=None) -> pp.TraversalIndex:
    """Every traversal's frames in world coordinates, one column each of a
    single rote.TraversalIndex (one shared grid: a query looks its cells up
    once for all traversals, which measured 1.6x faster than one grid per
    traversal even though the scan's own column is counted and dropped).
    With `region` (xmin, ymin, xmax, ymax): only the frames and points inside it."""
    from tqdm import tqdm

    clouds = []
    eye = np.eye(4)
    for t in tqdm(ctx.travs, desc="ppscore (map): index traversals", unit="trav", disable=not progress):
        fids = t.frames if region is None else [f for f in t.frames if _overlaps(ctx.bounds[f], region)]
        frames = [ctx.ds.points(f) for f in fids]
        poses = np.array([ctx.poses[f] for f in fids]).reshape(-1, 4, 4)
        cloud = (
            pp.aggregate_traversal(frames, poses, eye, num_threads=num_threads)
            if frames
            else np.zeros((0, 3), np.float32)
        )
        if region is not None:
            cloud = cloud[
                (cloud[:, 0] >= region[0])
                & (cloud[:, 1] >= region[1])
                & (cloud[:, 0] <= region[2])
                & (cloud[:, 1] <= region[3])
            ]
        clouds.append(cloud)
    return pp.TraversalIndex(clouds, radius, num_threads=num_threads)


def _overlaps(a, b) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


# --------------------------------------------------------------------------- reference mode

_REF = {}


def _init_reference(root, split, match_distance, radius, horizon, step, out, num_threads):
    ds = KittiDataset(root, split)
    _REF.update(
        ctx=_Context(ds, match_distance),
        radius=radius,
        horizon=horizon,
        step=step,
        out=Path(out),
        threads=num_threads,
        cache=OrderedDict(),
    )


def _cached_points(frame_id: str) -> np.ndarray:
    cache = _REF["cache"]
    if frame_id in cache:
        cache.move_to_end(frame_id)
        return cache[frame_id]
    pts = _REF["ctx"].ds.points(frame_id)
    cache[frame_id] = pts
    if len(cache) > 400:  # consecutive scans reuse most frames
        cache.popitem(last=False)
    return pts


def reference_frames(travelled: np.ndarray, anchor: int, horizon: float, step: float) -> list:
    """Indices of the frames of a traversal used for a scan: from `anchor`
    onwards, one every `step` metres of travel, up to `horizon` metres."""
    picked = [anchor]
    last = travelled[anchor]
    for j in range(anchor + 1, len(travelled)):
        d = travelled[j] - travelled[anchor]
        if d > horizon + 1e-9:
            break
        if travelled[j] - last >= step - 1e-9:
            picked.append(j)
            last = travelled[j]
    return picked


def _reference_task(plan: ScanPlan) -> int:
    ctx = _REF["ctx"]
    pose = ctx.poses[plan.frame_id]
    clouds = []
    for u in plan.others:
        trav = ctx.travs[u]
        idx = reference_frames(ctx.travelled[u], plan.anchors[u], _REF["horizon"], _REF["step"])
        frames = [_cached_points(trav.frames[j]) for j in idx]
        poses = np.array([ctx.poses[trav.frames[j]] for j in idx])
        clouds.append(pp.aggregate_traversal(frames, poses, pose, num_threads=_REF["threads"]))
    scan = ctx.ds.points(plan.frame_id)
    tau = pp.TraversalIndex(clouds, _REF["radius"], num_threads=_REF["threads"]).ppscore(
        scan, num_threads=_REF["threads"]
    )
    atomic_save_npy(_REF["out"] / f"{plan.frame_id}.npy", tau.astype(np.float32))
    return len(tau)


# --------------------------------------------------------------------------- report


def instance_groups(ds: KittiDataset) -> dict:
    """Per traversal, instance id -> category ("Car:moving", "Car:parked",
    "Car:persistent", ...), from the simulator's extras in traversals.json."""
    extra = ds.traversals.extra if ds.traversals is not None else {}
    persistent = set(extra.get("persistent_instances", []))
    groups = []
    for by_cat in extra.get("instances", []):
        g = {i: cat for cat, ids in by_cat.items() for i in ids}
        g.update({i: "Car:persistent" for i in persistent})
        groups.append(g)
    return {"groups": groups, "persistent": persistent}


# Point classes of the objects the report scores, id -> name.
_OBJECT_NAMES = {
    POINT_CLASS_IDS["Car"]: "Car",
    POINT_CLASS_IDS["Pedestrian"]: "Pedestrian",
    POINT_CLASS_IDS["Cyclist"]: "Cyclist",
}


def score_report(
    ds: KittiDataset, frames, *, output: str = "ppscore", max_points: int = 4_000_000, seed: int = 0
) -> dict:
    """AUROC of 1 - tau for mobile-object points against background points,
    overall and per class (and per kind of object where traversals.json
    says), over `frames`. Background = point classes below Car (road,
    buildings, ...). Parked cars that stay in every traversal are reported
    on their own ("Car:persistent") and left out of "mobile": no
    persistency prior can find them. For speed, at most `max_points` points
    (an even random sample) enter each AUROC."""
    tau, cat, cat_ids, total = _sampled_categories(ds, frames, output, max_points, seed)
    return _auroc_table(tau, cat, {v: k for k, v in cat_ids.items()}, total)


def _sampled_categories(ds: KittiDataset, frames, output: str, max_points: int, seed: int) -> tuple:
    """(tau, category code, category name -> code, total points) of the
    scans' points, at most `max_points` of them (an even random sample).
    Code 0 is background, -1 neither; the others number the categories in
    the order they are met."""
    info = instance_groups(ds)
    taus, cats = [], []
    cat_ids = {"background": 0}
    # The sample is drawn before the scans are read and taken scan by scan,
    # so that memory does not grow with the dataset (every score file holds
    # one score per point of its scan: ds.ppscore checks).
    total = sum(ds.num_points(f) or 0 for f in frames)
    keep = np.sort(np.random.default_rng(seed).choice(total, max_points, replace=False)) if total > max_points else None
    start = 0
    for f in frames:
        tau = ds.ppscore(f, output)
        cls, inst = ds.point_labels(f)
        if len(cls) != len(tau):
            raise ValueError(f"{ds.path(output, f)} has {len(tau)} scores for {len(cls)} points")
        t, _ = ds.traversals.locate(f) if ds.traversals is not None else (None, None)
        group = info["groups"][t] if t is not None and t < len(info["groups"]) else {}
        cat = _scan_categories(cls, inst, group, info["persistent"], cat_ids)
        if keep is not None:
            mine = keep[np.searchsorted(keep, start) : np.searchsorted(keep, start + len(tau))] - start
            tau, cat = tau[mine], cat[mine]
        start += len(cls)
        taus.append(tau)
        cats.append(cat)
    tau = np.concatenate(taus) if taus else np.zeros(0, np.float32)
    cat = np.concatenate(cats) if cats else np.zeros(0, np.int32)
    return tau, cat, cat_ids, total


def _scan_categories(cls: np.ndarray, inst: np.ndarray, group: dict, persistent: set, cat_ids: dict) -> np.ndarray:
    """Category code of each point of a scan: 0 background, -1 unlabeled,
    else its object's kind from `group` (instance id -> "Car:moving", ...)
    or its class; codes of new kinds are added to `cat_ids`."""
    car = POINT_CLASS_IDS["Car"]
    cat = np.full(len(cls), -1, np.int32)  # -1: neither (unlabeled)
    cat[(cls > 0) & (cls < car)] = 0
    obj = np.isin(cls, list(_OBJECT_NAMES))
    if obj.any():
        pair = (cls[obj].astype(np.int64) << 16) | inst[obj]
        uniq, inv = np.unique(pair, return_inverse=True)
        codes = np.empty(len(uniq), np.int32)
        for j, pk in enumerate(uniq.tolist()):
            ci, ii = pk >> 16, pk & 0xFFFF
            key = group.get(ii)
            if key is None:
                key = f"{_OBJECT_NAMES[ci]}:persistent" if ii in persistent and ci == car else _OBJECT_NAMES[ci]
            codes[j] = cat_ids.setdefault(key, len(cat_ids))
        cat[obj] = codes[inv.ravel()]
    return cat


def _auroc_table(tau: np.ndarray, cat: np.ndarray, code_name: dict, total: int) -> dict:
    """The report: each category's points, mean tau and AUROC against the
    background; each class over its kinds but persistent; "mobile" over all
    kinds but persistent."""
    bg = cat == 0
    out = {
        "points": int(len(tau)),
        "total_points": int(total),
        "sampled": bool(total > len(tau)),
        "background_points": int(bg.sum()),
        "background_mean_tau": float(tau[bg].mean()) if bg.any() else None,
        "classes": {},
    }

    def entry(mask):
        sel = mask | bg
        return {
            "points": int(mask.sum()),
            "mean_tau": float(tau[mask].mean()) if mask.any() else None,
            "auroc": auroc(1.0 - tau[sel], mask[sel]) if mask.any() and bg.any() else None,
        }

    mobile = np.zeros(len(cat), bool)
    for code, name in sorted(code_name.items(), key=lambda kv: kv[1]):
        if code == 0:
            continue
        m = cat == code
        out["classes"][name] = entry(m)
        if not name.endswith(":persistent"):
            mobile |= m
    # Per class over all its kinds except persistent.
    for cname in _OBJECT_NAMES.values():
        m = np.zeros(len(cat), bool)
        for code, name in code_name.items():
            if name.split(":")[0] == cname and not name.endswith(":persistent") and code != 0:
                m |= cat == code
        if m.any() and cname not in out["classes"]:
            out["classes"][cname] = entry(m)
    out["mobile"] = entry(mobile)
    return out


def format_report(rep: dict) -> str:
    sample = f"a random {rep['points']:,} of " if rep.get("sampled") else ""
    lines = [
        f"  AUROC of 1 - PP-score, object points vs. background ({sample}{rep.get('total_points', rep['points']):,}"
        f" points; background mean tau "
        f"{rep['background_mean_tau']:.3f}):"
        if rep.get("background_mean_tau") is not None
        else "  (no background points)"
    ]
    m = rep["mobile"]
    if m["auroc"] is not None:
        lines.append(
            f"    {'mobile objects (all)':<24} AUROC {m['auroc']:.4f}   mean tau {m['mean_tau']:.3f}   "
            f"{m['points']:,} points"
        )
    for name, e in sorted(rep["classes"].items()):
        if e["auroc"] is None:
            continue
        label = name.replace(":", " ")
        note = "  (stays in every traversal: not mobile)" if name.endswith(":persistent") else ""
        lines.append(
            f"    {label:<24} AUROC {e['auroc']:.4f}   mean tau {e['mean_tau']:.3f}   {e['points']:,} points{note}"
        )
    return "\n".join(lines)
