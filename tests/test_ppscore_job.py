"""The PP-score job (`rote ppscore DATASET`): map and reference modes."""

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rote.apps.cli import main
from rote.data import (
    KittiDataset,
    Traversal,
    write_calib,
    write_point_labels,
    write_pose,
    write_traversals,
    write_velodyne,
)
from rote.method.ppscore_job import reference_frames, run_ppscore_job
from rote.sim import calibration, get_preset, simulate

R = 0.3


def slow_tau(query, clouds, radius=R):
    """docs/method.md §2 the obvious way: cKDTree counts (strictly inside r), entropy / log T."""
    counts = np.column_stack(
        [
            cKDTree(c.astype(np.float64)).query_ball_point(
                query.astype(np.float64), radius * (1 - 1e-9), return_length=True
            )
            if len(c)
            else np.zeros(len(query))
            for c in clouds
        ]
    ).astype(float)
    total = counts.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        p = np.where(total > 0, counts / total, 0)
        h = -np.sum(np.where(p > 0, p * np.log(np.where(p > 0, p, 1)), 0), axis=1)
    return h / np.log(len(clouds))


def transform(points, pose):
    return points[:, :3].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    p = get_preset("lyft-like")
    preset = get_preset(p, route_length=80.0, traversals=4, lidar=dataclasses.replace(p.lidar, azimuth_steps=400))
    root = tmp_path_factory.mktemp("pp") / "world"
    simulate(root, preset, seed=1, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def map_run(world):
    return run_ppscore_job(world, mode="map", progress=False)


@pytest.fixture(scope="module")
def ref_run(world):
    return run_ppscore_job(world, mode="window", output="ppscore_ref", workers=2, progress=False)


def _plan(ds, fid, match=3.0):
    travs = ds.traversals
    t, _ = travs.locate(fid)
    q = ds.pose(fid)[:2, 3]
    others = {}
    for u, trav in enumerate(travs):
        if u == t:
            continue
        d = [np.linalg.norm(ds.pose(f)[:2, 3] - q) for f in trav.frames]
        if min(d) <= match:
            others[u] = int(np.argmin(d))
    return others


def test_map_mode_matches_a_slow_reference(world, map_run):
    ds = KittiDataset(world)
    assert map_run.scored and not set(map_run.scored) & set(map_run.dropped)
    assert sorted(map_run.scored + map_run.dropped) == sorted(ds.traversals.frames)
    for fid in map_run.scored[:: max(1, len(map_run.scored) // 3)]:
        others = _plan(ds, fid)
        clouds = [
            np.concatenate([transform(ds.points(f), ds.pose(f)) for f in ds.traversals[u].frames]).astype(np.float32)
            for u in sorted(others)
        ]
        q = transform(ds.points(fid), ds.pose(fid)).astype(np.float32)
        want = slow_tau(q, clouds)
        got = ds.ppscore(fid)
        assert got.dtype == np.float32 and got.shape == (len(q),)
        # Float32 world coordinates may move a neighbour across the radius
        # in rare cases; everything else agrees to float precision.
        close = np.abs(got - want) < 1e-5
        assert close.mean() > 0.999, fid


def test_reference_mode_matches_a_slow_reference(world, ref_run):
    ds = KittiDataset(world)
    assert ref_run.scored
    for fid in ref_run.scored[:: max(1, len(ref_run.scored) // 3)]:
        others = _plan(ds, fid)
        pose = ds.pose(fid)
        inv = np.linalg.inv(pose)
        clouds = []
        for u in sorted(others):
            frames = ds.traversals[u].frames
            xy = np.array([ds.pose(f)[:2, 3] for f in frames])
            travelled = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
            a = others[u]
            picked, last = [], -np.inf
            for j in range(a, len(frames)):  # every 2 m over 0-70 m ahead
                if travelled[j] - travelled[a] > 70:
                    break
                if travelled[j] - last >= 2 - 1e-9:
                    picked.append(j)
                    last = travelled[j]
            pts = [transform(transform(ds.points(frames[j]), ds.pose(frames[j])), inv) for j in picked]
            clouds.append(np.concatenate(pts).astype(np.float32))
        want = slow_tau(ds.points(fid)[:, :3], clouds)
        close = np.abs(ds.ppscore(fid, "ppscore_ref") - want) < 1e-5
        assert close.mean() > 0.999, fid


def test_reference_frame_rule():
    travelled = np.array([0.0, 1.5, 2.0, 3.9, 4.1, 30.0, 69.9, 70.5])
    assert reference_frames(travelled, 0, 70.0, 2.0) == [0, 2, 4, 5, 6]
    assert reference_frames(travelled, 3, 70.0, 2.0) == [3, 5, 6]  # 70.5 is < 2 m after 69.9
    assert reference_frames(travelled, 7, 70.0, 2.0) == [7]


def test_scores_separate_mobile_objects(world, map_run, ref_run):
    for run in (map_run, ref_run):
        rep = run.report
        assert rep["mobile"]["auroc"] > 0.85
        assert rep["mobile"]["mean_tau"] < 0.4 < rep["background_mean_tau"]
        assert {"Car", "Car:moving", "Car:parked"} <= set(rep["classes"])
        if "Car:persistent" in rep["classes"]:  # parked cars that never move look like background
            assert rep["classes"]["Car:persistent"]["mean_tau"] > 0.6
        saved = json.loads((run.output / "report.json").read_text())
        assert saved["mobile"]["auroc"] == pytest.approx(rep["mobile"]["auroc"])
        assert saved["mode"] == run.mode


def test_resume_and_settings_check(world, map_run):
    ds = KittiDataset(world)
    out = map_run.output
    lost = map_run.scored[:2]
    before = {f: (out / f"{f}.npy").read_bytes() for f in lost}
    for f in lost:
        (out / f"{f}.npy").unlink()
    again = run_ppscore_job(world, mode="map", progress=False, report=False)
    assert sorted(again.computed) == sorted(lost)
    assert all((out / f"{f}.npy").read_bytes() == before[f] for f in lost)
    nothing = run_ppscore_job(world, mode="map", progress=False, report=False)
    assert nothing.computed == [] and nothing.scored == map_run.scored
    with pytest.raises(ValueError, match=r"other settings \(radius: 0.3 -> 0.5\)"):
        run_ppscore_job(world, mode="map", radius=0.5, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        run_ppscore_job(world, mode="window", progress=False)
    assert len(KittiDataset(world, "val")) < len(ds)
    part = run_ppscore_job(world, mode="map", split="val", output="pp_val", progress=False, report=False)
    assert set(part.scored) <= set(KittiDataset(world, "val").frame_ids)


def test_bad_input(world, tmp_path):
    with pytest.raises(ValueError, match="unknown PP-score mode 'fast'"):
        run_ppscore_job(world, mode="fast", progress=False)
    with pytest.raises(ValueError, match="radius must be a positive"):
        run_ppscore_job(world, radius=0, progress=False)
    with pytest.raises(ValueError, match="plain folder name"):
        run_ppscore_job(world, output="../x", progress=False)
    with pytest.raises(FileNotFoundError, match="not found"):
        run_ppscore_job(tmp_path / "none", progress=False)
    # A dataset without traversals.json, then one with too few traversals.
    root = tmp_path / "two"
    calib = calibration(get_preset("kitti-like"))
    travs = []
    for t in range(2):
        fid = f"{t:06d}"
        write_velodyne(root / "velodyne" / f"{fid}.bin", np.zeros((4, 4), np.float32))
        write_calib(root / "calib" / f"{fid}.txt", calib)
        write_pose(root / "poses" / f"{fid}.txt", np.eye(4))
        travs.append(Traversal(str(t), [fid], [[0, 0, 0]]))
    with pytest.raises(FileNotFoundError, match="no traversals.json"):
        run_ppscore_job(root, progress=False)
    write_traversals(root / "traversals.json", travs)
    with pytest.raises(ValueError, match="at least 3"):
        run_ppscore_job(root, progress=False)


def make_street(root, *, far=False, drop_pose=False):
    """Three traversals of one flat street, two frames each; traversal 0 has
    a car and its road is sampled twice as densely."""
    rng = np.random.default_rng(0)
    g = np.stack(np.meshgrid(np.arange(-10, 10, 0.2), np.arange(-5, 5, 0.2)), -1).reshape(-1, 2)
    road = np.column_stack([g, np.full(len(g), -1.7)])
    car = np.column_stack([rng.uniform(3, 7, 300), rng.uniform(-1, 1, 300), rng.uniform(-1.2, -0.2, 300)])
    calib = calibration(get_preset("kitti-like"))
    travs, n = [], 0
    for t in range(3):
        frames = []
        for k in range(2):
            fid = f"{n:06d}"
            n += 1
            x = 1.0 * k + (500.0 * t if far else 0.0)
            pose = np.eye(4)
            pose[:3, 3] = [x, 0.1 * t, 1.7]
            parts = [road - [x - (500.0 * t if far else 0.0), 0.1 * t, 0]]
            if t == 0:
                parts.append(road + [0.1 - x, 0.1, 0])  # denser road in the scan's own traversal
                parts.append(car - [x, 0, 0])
            pts = np.concatenate(parts)
            labels = np.concatenate(
                [np.full(len(road), 1)] + ([np.full(len(road), 1), np.full(300, 10)] if t == 0 else [])
            )
            inst = np.where(labels == 10, 5, 0)
            write_velodyne(
                root / "velodyne" / f"{fid}.bin", np.column_stack([pts, np.zeros(len(pts))]).astype(np.float32)
            )
            write_calib(root / "calib" / f"{fid}.txt", calib)
            if not (drop_pose and n == 4):
                write_pose(root / "poses" / f"{fid}.txt", pose)
            write_point_labels(root / "point_labels" / f"{fid}.bin", labels, inst)
            frames.append((fid, pose[:3, 3]))
        travs.append(Traversal(str(t), [f for f, _ in frames], [p for _, p in frames]))
    write_traversals(root / "traversals.json", travs)
    return root


@pytest.mark.parametrize("mode", ["map", "window"])
def test_exact_scores_on_a_hand_made_street(tmp_path, mode):
    root = make_street(tmp_path / "street")
    res = run_ppscore_job(root, mode=mode, workers=1, progress=False)
    assert res.scored == [f"{i:06d}" for i in range(6)] and not res.dropped
    ds = KittiDataset(root)
    cls, _ = ds.point_labels("000000")
    tau = ds.ppscore("000000")
    # Car points: nothing near them in the two other traversals -> 0.
    assert (tau[cls == 10] == 0).all()
    # Road points: the other two traversals hold the same road -> 1; had the
    # scan's own (denser) traversal been counted, this would be below 1.
    inner = np.abs(ds.points("000000")[:, 0]) < 8
    assert np.allclose(tau[(cls == 1) & inner], 1.0)
    assert res.report["mobile"]["auroc"] == pytest.approx(1.0)


def test_far_traversals_and_missing_poses(tmp_path):
    with pytest.raises(ValueError, match="no scan has 2 other traversals"):
        run_ppscore_job(make_street(tmp_path / "far", far=True), progress=False)
    with pytest.raises(FileNotFoundError, match=r"1 scan\(s\) have no pose"):
        run_ppscore_job(make_street(tmp_path / "nopose", drop_pose=True), progress=False)


def test_cli(world, map_run, tmp_path, capsys):
    assert main(["ppscore", str(world), "--no-progress", "--plot", str(tmp_path / "fig")]) == 0
    out = capsys.readouterr().out
    assert "already done" in out and "mobile objects (all)" in out and "AUROC" in out
    pngs = list((tmp_path / "fig").glob("ppscore_*.png"))
    assert len(pngs) == 1 and pngs[0].stat().st_size > 10_000
    assert main(["ppscore"]) == 2
    assert "give a DATASET" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["ppscore", str(world), "--mode", "nearest"])
    assert main(["ppscore", "--example", "--out", str(tmp_path / "ex")]) == 0
    assert (tmp_path / "ex" / "ppscore_example.png").exists()


def test_reference_is_the_old_name_of_window_mode():
    from rote.method.ppscore_job import _checked_mode

    with pytest.warns(DeprecationWarning, match="PP-score mode 'reference' is deprecated.*'window'"):
        assert _checked_mode("reference", None, None, None) == _checked_mode("window", None, None, None)
