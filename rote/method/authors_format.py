"""``rote ppscore --mode authors``: the neighbour scans exactly as the
authors' public code selects them, scored with rote's PP-score.

Two rules, picked from the dataset (``rule="auto"``: ``ithaca365`` for a
set imported from Ithaca365's tables, else ``lyft``):

* ``lyft`` (Rote-DA / MODEST Lyft code). Positions are the *ego*
  positions (``traversals.json``'s ``ego`` extra, which ``rote import``
  writes; rote's own simulated sets have none, and the sensor positions
  stand in). For a scan o and every other traversal s: d_j = the 2-D
  straight-line distance from o to frame j of s; m = argmin d; s is used
  iff d_m <= 3 m. If s runs the same way as o (the dot product of the two
  headings is positive), slot D (D = 2, 4, ..., 70 m) takes the first
  j > m with d_j > D, else the last j < m with d_j > D (walking backwards
  through a drive in the other direction); a traversal with an empty slot
  is dropped. The 36 frames [m, j_2, ..., j_70] are aggregated as they
  are, so a frame that fills several slots (frames more than 2 m apart)
  is aggregated several times. A scan needs 2 such traversals.
* ``ithaca365`` (the Ithaca365 devkit). Scored: keyframes with accurate
  localisation (``bestpos`` position type >= 56) and a location token.
  Histories: the scans of other traversals with the same location token
  and position type >= 56, minus the drives of the dates the devkit
  ignores (low LiDAR reflectance), sorted by their height error,
  the first 20. Each history is its location scan plus, walking its drive
  forwards (sweeps included), the next scan whose 3-D ego distance from
  the location scan reaches 5 m, then 10 m, ... while the last one is
  under 70 m; each scan without its ego returns (|x| < 2 m and |y| < 2 m).
  A history is moved as the devkit moves it: into its location scan's
  LiDAR frame, then from there as if that LiDAR had the *query's*
  calibration (the same thing when one car drove every traversal).

The authors count neighbours within r inclusively (``radius_rule="le"``,
the default here; rote's other modes count strictly inside, "lt"). Where
``neighbours`` names a ``neighbours.json`` (``rote import lyft-kitti
--idx-info``), its frames are used instead of the rule.
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

from rote.geometry import ppscore as pp
from rote.utils.atomic import atomic_save_npy
from rote.utils.parallel import Task, run_batch

LYFT_THRESHOLDS = tuple(float(d) for d in range(2, 71, 2))  # 2, 4, ..., 70 m
ITHACA_IGNORED = ("02-03-2022", "11-29-2021", "12-02-2021", "12-03-2021", "12-19-2021b")
ACCURATE_POS_TYPE = 56
LE_FACTOR = 1.0 + 1e-6  # "<= r" as "< r (1 + 1e-6)": the index counts strictly inside


def effective_radius(radius: float, radius_rule: str) -> float:
    if radius_rule not in ("lt", "le"):
        raise ValueError(
            f"radius_rule must be 'lt' (strictly inside r, rote) or 'le' (within r, the authors' code), "
            f"got {radius_rule!r}"
        )
    return radius * LE_FACTOR if radius_rule == "le" else radius


# --------------------------------------------------------------------------- Lyft rule


def ego_tracks(travs, poses) -> list:
    """Per traversal, (F, 3) ego x, y, yaw: the ``ego`` extra of
    traversals.json where it is there, else the sensor poses."""
    ego = travs.extra.get("ego")
    out = []
    for t, trav in enumerate(travs):
        e = ego[t] if isinstance(ego, list) and t < len(ego) else None
        if e is not None and len(e) == len(trav):
            out.append(np.asarray(e, dtype=np.float64).reshape(-1, 3))
        else:
            out.append(
                np.array(
                    [[poses[f][0, 3], poses[f][1, 3], np.arctan2(poses[f][1, 0], poses[f][0, 0])] for f in trav.frames]
                ).reshape(-1, 3)
            )
    return out


def _first_beyond(d: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """For each threshold D, the first index i with d[i] > D (len(d) if none)."""
    if not len(d):
        return np.zeros(len(thresholds), int)
    return np.searchsorted(np.maximum.accumulate(d), thresholds, side="right")


def lyft_selection(ego: list, t: int, i: int, *, match_distance: float = 3.0, thresholds=LYFT_THRESHOLDS) -> list:
    """[(traversal u, [36 frame positions in u])] for frame i of traversal t."""
    th = np.asarray(thresholds, dtype=np.float64)
    xy, yaw = ego[t][i, :2], ego[t][i, 2]
    head = np.array([np.cos(yaw), -np.sin(yaw)])
    out = []
    for u, e in enumerate(ego):
        if u == t or not len(e):
            continue
        d = np.linalg.norm(e[:, :2] - xy, axis=1)
        m = int(np.argmin(d))
        if d[m] > match_distance:
            continue
        same = float(head @ [np.cos(e[m, 2]), -np.sin(e[m, 2])]) > 0
        if same:
            k = _first_beyond(d[m + 1 :], th)
            if (k >= len(d) - m - 1).any():
                continue
            idx = m + 1 + k
        else:
            rev = d[:m][::-1]
            k = _first_beyond(rev, th)
            if (k >= m).any():
                continue
            idx = m - 1 - k
        out.append((u, [m] + idx.tolist()))
    return out


# --------------------------------------------------------------------------- Ithaca365 rule


def ithaca_tables(travs, poses):
    """What the Ithaca365 rule needs from an imported set: per frame its
    info (location token, bestpos, scene name, keyframe flag) and its ego
    pose, and per frame its sensor -> ego matrix."""
    info = travs.extra.get("frame_info") or {}
    s2e = travs.extra.get("sensor_to_ego") or {}
    if not info or not s2e:
        raise ValueError(
            "the ithaca365 rule needs a set imported with `rote import ithaca365` (traversals.json "
            "with frame_info and sensor_to_ego); import with --sweeps so that the drives' sweeps are there"
        )
    mats = {k: np.asarray(v, dtype=np.float64) for k, v in s2e.items()}
    c = {f: mats[info[f]["calibrated_sensor"]] for f in travs.frames}
    ego = {f: poses[f] @ np.linalg.inv(c[f]) for f in travs.frames}
    return info, c, ego


def ithaca_selection(
    travs,
    info,
    ego,
    fid,
    *,
    num_histories: int = 20,
    horizon: float = 70.0,
    step: float = 5.0,
    ignored=ITHACA_IGNORED,
    min_pos_type: int = ACCURATE_POS_TYPE,
) -> list:
    """[(traversal u, [frame positions in u])] for frame `fid`, or [] if it is
    not a scored scan."""
    me = info.get(fid, {})
    loc = me.get("location_token", "")
    if not me.get("keyframe") or not loc or (me.get("pos_type") or 0) < min_pos_type:
        return []
    t, _ = travs.locate(fid)
    cands = []
    for u, trav in enumerate(travs):
        if u == t:
            continue
        hits = [j for j, f in enumerate(trav.frames) if info.get(f, {}).get("location_token") == loc]
        if not hits:
            continue
        j = hits[-1]
        h = info[trav.frames[j]]
        if (h.get("pos_type") or 0) < min_pos_type or h.get("scene", trav.name) in ignored:
            continue
        hs = h.get("hgt_stdev")
        cands.append((np.inf if hs is None else float(hs), u, j))
    cands.sort(key=lambda c: c[0])  # stable: ties keep the traversal order
    out = []
    for _, u, a in cands[:num_histories]:
        frames = travs[u].frames
        start = ego[frames[a]][:3, 3]
        picked, target, cur = [a], step, a
        while np.linalg.norm(ego[frames[cur]][:3, 3] - start) < horizon and cur + 1 < len(frames):
            cur += 1
            if np.linalg.norm(ego[frames[cur]][:3, 3] - start) < target:
                continue
            picked.append(cur)
            target += step
        out.append((u, picked))
    return out


# --------------------------------------------------------------------------- the job


class _PointCache:
    def __init__(self, ds, size: int = 600):
        self.ds, self.size = ds, size
        self.data = OrderedDict()
        self.lock = threading.Lock()

    def __call__(self, fid):
        with self.lock:
            if fid in self.data:
                self.data.move_to_end(fid)
                return self.data[fid]
        pts = self.ds.points(fid)
        with self.lock:
            self.data[fid] = pts
            if len(self.data) > self.size:
                self.data.popitem(last=False)
        return pts


def authors_plans(ctx, frames, *, rule: str, match_distance: float = 3.0, neighbours=None) -> dict:
    """{frame id: [(traversal index, [frame positions])]} for every frame."""
    travs = ctx.travs
    plans = {}
    if neighbours is not None:
        names = {t.name: u for u, t in enumerate(travs)}
        for fid in frames:
            entries = []
            for name, fids in neighbours.get(fid, []):
                if name not in names:
                    raise ValueError(f"neighbours: frame {fid} names traversal {name!r}, which traversals.json lacks")
                u = names[name]
                pos = {f: j for j, f in enumerate(travs[u].frames)}
                missing = [f for f in fids if f not in pos]
                if missing:
                    raise ValueError(f"neighbours: frame {fid}: frame {missing[0]} is not in traversal {name!r}")
                entries.append((u, [pos[f] for f in fids]))
            plans[fid] = entries
        return plans
    if rule == "lyft":
        ego = ego_tracks(travs, ctx.poses)
        for fid in frames:
            t, i = travs.locate(fid)
            plans[fid] = lyft_selection(ego, t, i, match_distance=match_distance)
    elif rule == "ithaca365":
        info, _, ego = ithaca_tables(travs, ctx.poses)
        for fid in frames:
            plans[fid] = ithaca_selection(travs, info, ego, fid)
    else:
        raise ValueError(f"unknown authors' rule {rule!r}; choose lyft or ithaca365")
    return plans


def pick_rule(travs, rule: str) -> str:
    if rule != "auto":
        return rule
    src = travs.extra.get("source") or {}
    return "ithaca365" if src.get("format") == "ithaca365" else "lyft"


def run_authors(
    ctx,
    frames,
    out,
    *,
    rule: str,
    radius: float,
    radius_rule: str,
    match_distance: float,
    neighbours=None,
    workers=None,
    num_threads=None,
    progress: bool = True,
):
    """Score `frames` by the authors' selection into `out`; returns
    (batch result, scored frame ids, dropped frame ids)."""
    import os

    plans = authors_plans(ctx, frames, rule=rule, match_distance=match_distance, neighbours=neighbours)
    usable = [f for f in frames if len(plans[f]) >= 2]
    dropped = [f for f in frames if len(plans[f]) < 2]
    if not usable:
        raise ValueError(
            f"no scan has 2 other traversals by the authors' {rule} rule (for Lyft: a traversal within "
            f"{match_distance} m that goes on for 70 m; for Ithaca365: keyframes with location tokens "
            "and accurate bestpos)"
        )
    r_eff = effective_radius(radius, radius_rule)
    points = _PointCache(ctx.ds)
    ithaca = rule == "ithaca365" and neighbours is None
    if ithaca:
        _, calib, ego = ithaca_tables(ctx.travs, ctx.poses)
    threads = 1 if num_threads is None else num_threads

    def score(fid: str) -> int:
        pose = ctx.poses[fid]
        clouds = []
        for u, idx in plans[fid]:
            fids = [ctx.travs[u].frames[j] for j in idx]
            frames_ = [points(f) for f in fids]
            if ithaca:
                # As the devkit moves a history: its scans into the LiDAR frame of
                # its location scan h (with h's calibration), then that frame into
                # the query's as if h's LiDAR had the query's calibration.
                h = fids[0]
                base = ego[h] @ calib[fid] @ np.linalg.inv(calib[h]) @ np.linalg.inv(ego[h])
                poses = np.array([base @ ego[f] @ calib[h] for f in fids])
                clouds.append(pp.aggregate_traversal(frames_, poses, pose, ego_box=2.0, num_threads=threads))
            else:
                poses = np.array([ctx.poses[f] for f in fids])
                clouds.append(pp.aggregate_traversal(frames_, poses, pose, num_threads=threads))
        tau = pp.TraversalIndex(clouds, r_eff, num_threads=threads).ppscore(ctx.ds.points(fid), num_threads=threads)
        atomic_save_npy(out / f"{fid}.npy", tau.astype(np.float32))
        return len(tau)

    tasks = [Task(f, (f,), [out / f"{f}.npy"]) for f in usable]
    res = run_batch(
        score,
        tasks,
        workers=workers or os.cpu_count() or 1,
        backend="thread",
        desc=f"ppscore (authors, {rule})",
        progress=progress,
    )
    return res, usable, dropped


# --------------------------------------------------------------------------- export


def export_authors(ds, frames, output: str, dest) -> tuple:
    """Copy the PP-scores of `frames` (``ds/<output>/``) where the authors'
    OpenPCDet fork reads them: ``NNNNNN.npy`` (frame id; Lyft-KITTI keeps
    the conversion's ids) or ``<sample_token>.npy`` for sets imported from
    tables (Ithaca365, nuScenes, Lyft; scans without a sample token, i.e.
    sweeps, are not exported). float32, one value per point of the raw scan
    in file order. Returns (written, left out)."""
    from pathlib import Path

    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    travs = ds.traversals
    info = (travs.extra.get("frame_info") or {}) if travs is not None else {}
    by_token = (
        (travs.extra.get("source") or {}).get("format") in ("ithaca365", "nuscenes", "lyft")
        if travs is not None
        else False
    )
    written, left = [], []
    for f in frames:
        tau = ds.ppscore(f, output).astype(np.float32)
        n = len(ds.points(f))
        if len(tau) != n:
            raise ValueError(f"{ds.path(output, f)}: {len(tau)} scores for a scan of {n} points")
        name = info.get(f, {}).get("sample_token") if by_token else f
        if not name:
            left.append(f)
            continue
        atomic_save_npy(dest / f"{name}.npy", tau)
        written.append(name)
    return written, left
