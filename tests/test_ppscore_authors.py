"""`rote ppscore --mode authors`: the authors' neighbour selection, checked
against the authors' pipelines rewritten here from their documented rules
(poses, selection, aggregation in their fixed frame with float32 poses,
cKDTree counts within r, their entropy with its 1e-8 terms)."""

import json

import numpy as np
import pytest
from _import_layouts import ITHACA_DATES, rz, world, write_lyft_kitti, write_tables
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rote.apps.cli import main
from rote.data import KittiDataset
from rote.data.importers import import_dataset, write_neighbours
from rote.method.authors_format import ITHACA_IGNORED, ithaca_selection, ithaca_tables, lyft_selection
from rote.method.ppscore_job import run_ppscore_job

R = 0.3


def authors_entropy(counts):
    c = np.asarray(counts, float)
    p = c / (c.sum(axis=1, keepdims=True) + 1e-8)
    return (-p * np.log(p + 1e-8)).sum(axis=1) / np.log(c.shape[1])


def transform(m, pts):
    return pts @ m[:3, :3].T + m[:3, 3]


# ----------------------------------------------------------------------------- Lyft


def authors_select(xy, heads, tracks, a, i, max_dist=3.0):
    """The §4 rule as the authors' split script applies it: [(s, [36 positions])]."""
    out = []
    o = tracks[a][i]
    for s, track in enumerate(tracks):
        if s == a:
            continue
        d = np.array([np.linalg.norm(xy[j] - xy[o]) for j in track])
        m = int(np.argmin(d))
        if d[m] > max_dist:
            continue
        same = heads[o] @ heads[track[m]] > 0
        idx = [m]
        for dist in range(2, 71, 2):
            if same:
                js = [j for j in range(m + 1, len(track)) if d[j] > dist]
                j = js[0] if js else None
            else:
                js = [j for j in range(0, m) if d[j] > dist]
                j = js[-1] if js else None
            if j is None:
                break
            idx.append(j)
        if len(idx) == 36:
            out.append((s, idx))
    return out


def test_lyft_selection_against_the_rule():
    rng = np.random.default_rng(0)
    # Four drives of a 150 m road, 1.5-6 m between frames; drive 2 goes the other way, drive 3 stops short.
    tracks, xy, heads, ego = [], {}, {}, []
    n = 0
    for t in range(4):
        s = np.cumsum(rng.uniform(1.5, 6.0, 60 if t != 3 else 15))
        if t == 2:
            s = s[::-1]
        lat = rng.normal(0, 0.5)
        yaw = np.pi if t == 2 else 0.0
        track, e = [], []
        for x in s:
            xy[n] = np.array([x, lat])
            heads[n] = np.array([np.cos(yaw), -np.sin(yaw), 0.0])
            e.append([x, lat, yaw])
            track.append(n)
            n += 1
        tracks.append(track)
        ego.append(np.array(e))
    seen_back = seen_repeat = seen_drop = False
    for a, track in enumerate(tracks):
        for i in range(len(track)):
            want = authors_select(xy, heads, tracks, a, i)
            got = lyft_selection(ego, a, i)
            assert [(u, list(map(int, idx))) for u, idx in got] == want
            seen_back |= any(u == 2 or a == 2 for u, _ in want)
            seen_repeat |= any(len(set(idx)) < 36 for _, idx in want)
            seen_drop |= 0 < len(want) < 2
    assert seen_back and seen_repeat and seen_drop


def authors_lyft_scores(train, tracks, frames, r=R):
    """Their pipeline on a Lyft-KITTI tree: float32 poses, the selection,
    clouds in the frame of the first qualifying traversal's nearest scan."""
    k = rz(np.pi).astype(np.float32)
    e, l = {}, {}
    ids = [f for t in tracks for f in t]
    for f in ids:
        ox = np.array([float(v) for v in (train / "oxts" / f"{f:06d}.txt").read_text().split()])
        m = np.eye(4)
        m[:3, :3] = Rotation.from_euler("xyz", ox[3:]).as_matrix()
        m[:3, 3] = ox[:3]
        e[f] = m.astype(np.float32)
        l[f] = np.load(train / "l2e" / f"{f:06d}.npy").astype(np.float32)
    xy = {f: e[f][:2, 3].astype(np.float64) for f in ids}
    heads = {f: e[f][0, :3].astype(np.float64) for f in ids}

    def rel(q, fixed):  # T(query -> fixed)
        return np.linalg.inv(k) @ np.linalg.inv(l[fixed]) @ np.linalg.inv(e[fixed]) @ e[q] @ l[q] @ k

    def pts(f):
        return np.fromfile(train / "velodyne" / f"{f:06d}.bin", "<f4").reshape(-1, 4)[:, :3]

    out = {}
    for fid in frames:
        a = next(t for t, tr in enumerate(tracks) if fid in tr)
        valid = authors_select(xy, heads, tracks, a, tracks[a].index(fid))
        if len(valid) < 2:
            continue
        fixed = tracks[valid[0][0]][valid[0][1][0]]
        clouds = [
            np.concatenate([transform(rel(tracks[s][j], fixed), pts(tracks[s][j])) for j in idx]) for s, idx in valid
        ]
        scan = transform(rel(fid, fixed), pts(fid)).astype(np.float32)
        counts = np.column_stack([cKDTree(c).query_ball_point(scan, r, return_length=True) for c in clouds])
        out[fid] = authors_entropy(counts).astype(np.float32)
    return out


@pytest.fixture(scope="module")
def lyft_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("auth") / "lyft"
    tl, _, _ = write_lyft_kitti(world(), root)
    out = root.parent / "imported"
    import_dataset("lyft-kitti", root, out, track_list=tl, progress=False)
    return root, json.loads(tl.read_text()), out


def test_authors_mode_reproduces_their_lyft_scores(lyft_set):
    root, tracks, out = lyft_set
    candidates = [f for t in tracks for f in t[:12:3]]
    want = authors_lyft_scores(root / "training", tracks, candidates)
    assert len(want) >= 4
    frames = [f"{f:06d}" for f in candidates]
    res = run_ppscore_job(out, mode="authors", frames=frames, output="pp_authors", progress=False, report=False)
    assert sorted(res.scored) == sorted(f"{f:06d}" for f in want)  # the same scans scored, the same dropped
    got = np.concatenate([np.load(res.output / f"{f:06d}.npy") for f in want])
    ref = np.concatenate(list(want.values()))
    assert np.mean(np.abs(got - ref) <= 1e-3) >= 0.999
    params = json.loads((res.output / "params.json").read_text())
    assert params["mode"] == "authors" and params["rule"] == "lyft" and params["radius_rule"] == "le"
    # rote's own window rule picks other frames: the scores differ.
    win = run_ppscore_job(out, mode="window", frames=frames, output="pp_window", progress=False, report=False)
    both = [f for f in win.scored if f in set(res.scored)]
    a = np.concatenate([np.load(win.output / f"{f}.npy") for f in both])
    b = np.concatenate([np.load(res.output / f"{f}.npy") for f in both])
    assert np.mean(np.abs(a - b) <= 1e-3) < 0.9


def test_idx_info_import(lyft_set, tmp_path):
    """The authors' idx-info pickle (numpy int64 positions) -> neighbours.json -> the same scores as the rule."""
    import pickle

    pytest.importorskip("rote.utils.safe_pickle")
    root, tracks, out = lyft_set
    train = root / "training"
    xy, heads = {}, {}
    for f in (f for t in tracks for f in t):
        ox = np.array([float(v) for v in (train / "oxts" / f"{f:06d}.txt").read_text().split()])
        xy[f], heads[f] = ox[:2], Rotation.from_euler("xyz", ox[3:]).as_matrix()[0]
    info = {}
    for a, track in enumerate(tracks):
        for i, f in enumerate(track[:6]):
            valid = authors_select(xy, heads, tracks, a, i)
            if len(valid) >= 2:
                info[f] = (a, i, [(s, np.array(idx, dtype=np.int64)) for s, idx in valid])
    assert info
    pk = tmp_path / "idx_info.pkl"
    pk.write_bytes(pickle.dumps(info))
    tl = tmp_path / "tl.json"
    tl.write_text(json.dumps(tracks))
    dst = tmp_path / "dst"
    res = import_dataset("lyft-kitti", root, dst, track_list=tl, idx_info=pk, progress=False)
    assert any("idx-info" in n for n in res.notes)
    frames = [f"{f:06d}" for f in info]
    a = run_ppscore_job(dst, mode="authors", frames=frames, output="pp_rule", progress=False, report=False)
    b = run_ppscore_job(
        dst,
        mode="authors",
        frames=frames,
        output="pp_idx",
        neighbours=dst / "neighbours.json",
        progress=False,
        report=False,
    )
    assert sorted(a.scored) == sorted(b.scored) == sorted(frames)
    for f in frames:
        assert np.array_equal(np.load(a.output / f"{f}.npy"), np.load(b.output / f"{f}.npy"))


def test_neighbours_file_and_export(lyft_set, tmp_path):
    root, tracks, out = lyft_set
    fid = f"{tracks[0][2]:06d}"
    ds = KittiDataset(out)
    # A neighbours file (as from --idx-info) with the rule's own frames gives the same scores.
    from rote.method.authors_format import authors_plans
    from rote.method.ppscore_job import _Context

    ctx = _Context(ds, 3.0)
    plan = authors_plans(ctx, [fid], rule="lyft")[fid]
    nb = {fid: [[ds.traversals[u].name, [ds.traversals[u].frames[j] for j in idx]] for u, idx in plan]}
    write_neighbours(tmp_path / "nb.json", nb, source="test", rule="authors-lyft")
    a = run_ppscore_job(out, mode="authors", frames=[fid], output="pp_a", progress=False, report=False)
    b = run_ppscore_job(
        out, mode="authors", frames=[fid], output="pp_nb", neighbours=tmp_path / "nb.json", progress=False, report=False
    )
    assert np.array_equal(np.load(a.output / f"{fid}.npy"), np.load(b.output / f"{fid}.npy"))
    # --export authors: NNNNNN.npy, float32, one per point of the raw scan.
    exp = tmp_path / "exp"
    assert (
        main(
            [
                "ppscore",
                str(out),
                "--mode",
                "authors",
                "--output",
                "pp_a",
                "--export",
                "authors",
                str(exp),
                "--no-progress",
            ]
        )
        == 0
    )
    tau = np.load(exp / f"{fid}.npy")
    raw = np.fromfile(root / "training" / "velodyne" / f"{fid}.bin", "<f4").reshape(-1, 4)
    assert tau.dtype == np.float32 and tau.shape == (len(raw),)
    # ... and `rote import` takes such files in.
    back = tmp_path / "back"
    tl = tmp_path / "tl.json"
    tl.write_text(json.dumps(tracks))
    res = import_dataset("lyft-kitti", root, back, track_list=tl, ppscores=exp, progress=False)
    assert np.array_equal(KittiDataset(back).ppscore(fid, "ppscore_authors"), tau) and res.frames


# ----------------------------------------------------------------------------- Ithaca365


def devkit_scores(root, queries, num_histories=20, r=R):
    """The Ithaca365 devkit's PP-score for keyframe sample_data tokens, from the JSON tables."""
    tdir = root / "v1.1"
    load = lambda n: {x["token"]: x for x in json.loads((tdir / f"{n}.json").read_text())}  # noqa: E731
    sd, ep, cs, sample, scene = (load(n) for n in ("sample_data", "ego_pose", "calibrated_sensor", "sample", "scene"))
    order = json.loads((tdir / "sample_data.json").read_text())

    def mat(rec):
        m = np.eye(4)
        w, x, y, z = rec["rotation"]
        m[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        m[:3, 3] = rec["translation"]
        return m

    def scan(tok):
        return np.fromfile(root / sd[tok]["filename"], "<f4").reshape(-1, 4)

    def no_ego(p):
        return p[~((np.abs(p[:, 0]) < 2) & (np.abs(p[:, 1]) < 2))]

    scene_of = lambda tok: sample[sd[tok]["sample_token"]]["scene_token"]  # noqa: E731
    by_loc = {}
    for rec in order:
        if rec.get("location_token"):
            by_loc.setdefault(rec["location_token"], {})[scene_of(rec["token"])] = rec["token"]
    out = {}
    for q in queries:
        if sd[q]["bestpos"]["field.pos_type.type"] < 56:
            continue  # not in the scored set (sample_with_accurate_localization)
        e_q, c_q = mat(ep[sd[q]["ego_pose_token"]]), mat(cs[sd[q]["calibrated_sensor_token"]])
        toks = list(by_loc[sd[q]["location_token"]].values())
        toks = [toks[i] for i in np.argsort([sd[t]["bestpos"]["field.hgt_stdev"] for t in toks], kind="stable")]
        toks.remove(q)
        toks = [t for t in toks if sd[t]["bestpos"]["field.pos_type.type"] >= 56]
        toks = [t for t in toks if scene[scene_of(t)]["name"] not in ITHACA_IGNORED][:num_histories]
        clouds = []
        for h in toks:
            e_h, c_h = mat(ep[sd[h]["ego_pose_token"]]), mat(cs[sd[h]["calibrated_sensor_token"]])
            parts, cur, target = [no_ego(scan(h))], h, 5.0
            cur_e = e_h
            while np.linalg.norm(cur_e[:3, 3] - e_h[:3, 3]) < 70 and sd[cur]["next"]:
                cur = sd[cur]["next"]
                cur_e = mat(ep[sd[cur]["ego_pose_token"]])
                if np.linalg.norm(cur_e[:3, 3] - e_h[:3, 3]) < target:
                    continue
                # first into the location scan's LiDAR frame, with its calibration
                parts.append(transform(np.linalg.inv(c_h) @ np.linalg.inv(e_h) @ cur_e @ c_h, no_ego(scan(cur))[:, :3]))
                target += 5.0
            parts[0] = parts[0][:, :3]
            dense = np.concatenate(parts)
            clouds.append(transform(np.linalg.inv(c_q) @ np.linalg.inv(e_q) @ e_h @ c_q, dense).astype(np.float32))
        if len(clouds) < 2:
            continue
        counts = np.column_stack([cKDTree(c).query_ball_point(scan(q)[:, :3], r, return_length=True) for c in clouds])
        out[q] = authors_entropy(counts).astype(np.float32)
    return out


@pytest.fixture(scope="module")
def ithaca_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("ith") / "src"
    sd, samples = write_tables(world(), root, "ithaca365", bad_pos_type=[(1, 2)], hgt={0: 0.3, 1: 0.1, 2: 0.2})
    out = root.parent / "imported"
    import_dataset("ithaca365", root, out, sweeps=True, progress=False)
    return root, sd, samples, out


def test_authors_mode_reproduces_the_ithaca365_devkit(ithaca_set):
    root, sd, samples, out = ithaca_set
    ds = KittiDataset(out)
    info = ds.traversals.extra["frame_info"]
    keys = [f for f in ds.traversals.frames if info[f]["keyframe"]]
    picked = keys[::3]
    want = devkit_scores(root, [info[f]["sample_data_token"] for f in picked])
    res = run_ppscore_job(out, mode="authors", frames=picked, output="pp_ith", progress=False, report=False)
    assert json.loads((res.output / "params.json").read_text())["rule"] == "ithaca365"
    by_tok = {info[f]["sample_data_token"]: f for f in picked}
    assert sorted(res.scored) == sorted(by_tok[t] for t in want) and len(want) >= 3
    got = np.concatenate([np.load(res.output / f"{by_tok[t]}.npy") for t in want])
    ref = np.concatenate(list(want.values()))
    assert np.mean(np.abs(got - ref) <= 1e-3) >= 0.999
    # Export by sample token.
    exp = out.parent / "exp"
    assert (
        main(
            [
                "ppscore",
                str(out),
                "--mode",
                "authors",
                "--output",
                "pp_ith",
                "--export",
                "authors",
                str(exp),
                "--no-progress",
            ]
        )
        == 0
    )
    f = res.scored[0]
    assert np.array_equal(np.load(exp / f"{info[f]['sample_token']}.npy"), np.load(res.output / f"{f}.npy"))


def test_ithaca365_selection_rules(ithaca_set):
    _, _, _, out = ithaca_set
    ds = KittiDataset(out)
    travs = ds.traversals
    info, _, ego = ithaca_tables(travs, {f: ds.pose(f) for f in travs.frames})
    keys = {t: [f for f in trav.frames if info[f]["keyframe"]] for t, trav in enumerate(travs)}
    bad = keys[1][2]  # inaccurate bestpos: not scored, and no one's history
    assert info[bad]["pos_type"] < 56 and ithaca_selection(travs, info, ego, bad) == []
    loc = info[bad]["location_token"]
    q = next(f for f in keys[0] if info[f]["location_token"] == loc)
    assert [u for u, _ in ithaca_selection(travs, info, ego, q)] == [2]
    # Histories sorted by height error (traversal 1: 0.1 m, 2: 0.2 m), at most num_histories.
    q = keys[0][1]
    assert [u for u, _ in ithaca_selection(travs, info, ego, q)] == [1, 2]
    assert [u for u, _ in ithaca_selection(travs, info, ego, q, num_histories=1)] == [1]
    # The dates the devkit ignores.
    assert [u for u, _ in ithaca_selection(travs, info, ego, q, ignored=(ITHACA_DATES[1],))] == [2]
    # Each history: its location scan, then a scan each time the ego distance reaches 5, 10, ... m, to 70 m.
    for u, idx in ithaca_selection(travs, info, ego, q):
        pos = np.array([ego[travs[u].frames[j]][:3, 3] for j in idx])
        d = np.linalg.norm(pos - pos[0], axis=1)
        assert idx == sorted(idx) and d[0] == 0 and np.all(np.diff(d) > 0) and d[-2] < 70
