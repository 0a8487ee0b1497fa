"""`rote import lyft-kitti`: the MODEST / Rote-DA Lyft conversion."""

import json
import pickle

import numpy as np
import pytest
from _import_layouts import lever_arm, rz, world, world_ppscores, write_lyft_kitti
from scipy.spatial.transform import Rotation

from rote.apps.cli import main
from rote.data import KittiDataset, read_labels
from rote.data.importers import ImportDataError, import_dataset
from rote.data.importers.base import ClassMap, euler_xyz_to_matrix, quat_to_matrix
from rote.data.importers.lyft_kitti import lyft_kitti_pose
from rote.method.ppscore_job import run_ppscore_job


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    root = tmp_path_factory.mktemp("lk") / "lyft"
    tracks, egos, l2es = write_lyft_kitti(world(), root)
    return root, tracks, egos, l2es


@pytest.fixture(scope="module")
def imported(src, tmp_path_factory):
    root, tracks, _, _ = src
    out = tmp_path_factory.mktemp("lk_out") / "dst"
    res = import_dataset("lyft-kitti", root, out, track_list=tracks, progress=False)
    return out, res


def test_golden_formulas():
    rng = np.random.default_rng(3)
    for _ in range(5):
        rpy = rng.uniform(-0.2, 0.2, 3) + [0, 0, rng.uniform(-np.pi, np.pi)]
        e = np.eye(4)
        e[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
        e[:3, 3] = rng.uniform(-1000, 1000, 3)
        assert np.allclose(euler_xyz_to_matrix(*rpy), e[:3, :3], atol=1e-12)
        q = Rotation.from_euler("xyz", rpy).as_quat()  # x y z w
        assert np.allclose(quat_to_matrix([q[3], *q[:3]]), e[:3, :3], atol=1e-12)
        l = lever_arm(int(rng.integers(4))).astype(np.float32).astype(float)
        oxts = [*e[:3, 3], *Rotation.from_matrix(e[:3, :3]).as_euler("xyz")]
        pose = lyft_kitti_pose(oxts, l)
        assert np.allclose(pose, e @ l @ rz(np.pi), atol=1e-9)
        # Through the calibration's Tr_imu_to_velo = (K^-1 L^-1)[:3].
        imu = np.vstack([(np.linalg.inv(rz(np.pi)) @ np.linalg.inv(l))[:3], [0, 0, 0, 1]])
        assert np.allclose(pose, e @ np.linalg.inv(imu), atol=1e-9)


def test_relative_pose_matches_the_authors_formula(src, imported):
    """T(query -> fixed) = K^-1 L_f^-1 E_f^-1 E_q L_q K with float32 poses,
    as the authors compose it, equals P_f^-1 P_q of the imported poses."""
    _, _, egos, l2es = src
    ds = KittiDataset(imported[0])
    k = rz(np.pi).astype(np.float32)
    frames = ds.traversals.frames
    for f, q in [(frames[0], frames[5]), (frames[3], frames[-1]), (frames[10], frames[30])]:
        e_f, e_q = egos[f].astype(np.float32), egos[q].astype(np.float32)
        l_f, l_q = l2es[f].astype(np.float32), l2es[q].astype(np.float32)
        want = np.linalg.inv(k) @ np.linalg.inv(l_f) @ np.linalg.inv(e_f) @ e_q @ l_q @ k
        got = np.linalg.inv(ds.pose(f)) @ ds.pose(q)
        assert np.abs(got[:3, :3] - want[:3, :3]).max() < 1e-5
        assert np.abs(got[:3, 3] - want[:3, 3]).max() < 1e-3  # float32 at ~100 m


def test_import_round_trip(imported):
    out, res = imported
    truth = KittiDataset(world())
    ds = KittiDataset(out)
    assert res.frames == len(truth) and res.traversals == len(truth.traversals) and not res.skipped
    assert [t.frames for t in ds.traversals] == [t.frames for t in truth.traversals]  # frame ids kept
    for fid in truth.frame_ids:
        p, q = ds.pose(fid), truth.pose(fid)
        assert np.abs(p[:3, :3] - q[:3, :3]).max() < 1e-6 and np.abs(p[:3, 3] - q[:3, 3]).max() < 1e-4
        assert ds.path("velodyne", fid).is_symlink()
        assert np.array_equal(ds.points(fid), truth.points(fid))
    fid = truth.frame_ids[len(truth) // 2]
    a, b = ds.labels(fid), truth.labels(fid)
    assert list(a.names) == list(b.names) and np.allclose(a.location, b.location)
    # Ego positions (oxts) are stored as extras: the lever arm away from the sensor.
    ego = np.array(ds.traversals.extra["ego"][0])
    gap = np.linalg.norm(ego[:, :2] - ds.traversals[0].positions[:, :2], axis=1)
    assert np.allclose(gap, 1.2, atol=0.05)
    assert (out / "import.json").is_file() and (out / "ImageSets" / "all.txt").is_file()


def test_ppscores_of_the_import_are_the_worlds(imported):
    out, _ = imported
    truth = world_ppscores(world())
    res = run_ppscore_job(out, mode="map", progress=False, report=False)
    assert sorted(res.scored) == sorted(truth.scored)
    got = np.concatenate([np.load(res.output / f"{f}.npy") for f in res.scored])
    want = np.concatenate([np.load(truth.output / f"{f}.npy") for f in res.scored])
    assert np.mean(np.abs(got - want) < 1e-3) >= 0.999


def test_resume_and_settings(src, imported, tmp_path):
    root, tracks, _, _ = src
    out, _ = imported
    again = import_dataset("lyft-kitti", root, out, track_list=tracks, progress=False)
    assert again.written == 0 and again.resumed == again.frames
    with pytest.raises(ImportDataError, match="other options"):
        import_dataset("lyft-kitti", root, out, track_list=tracks, copy=True, progress=False)


def test_kitti2nu_variant(tmp_path):
    """MODEST's nuScenes variant: the same formula with a 90-degree turn."""
    root = tmp_path / "nus"
    tl, _, _ = write_lyft_kitti(world(), root, kitti2nu=True)
    res = import_dataset("lyft-kitti", root, tmp_path / "out", track_list=tl, kitti2nu=True, progress=False)
    ds, truth = KittiDataset(tmp_path / "out"), KittiDataset(world())
    assert res.frames == len(truth)
    for fid in truth.frame_ids[::9]:
        assert np.abs(ds.pose(fid) - truth.pose(fid)).max() < 1e-4
    with pytest.raises(ImportDataError, match="matches with --kitti2nu"):
        import_dataset("lyft-kitti", root, tmp_path / "out2", track_list=tl, progress=False)


def test_class_map_and_dynamic(tmp_path):
    root = tmp_path / "dyn"
    tracks, _, _ = write_lyft_kitti(world(), root, names="Dynamic")
    cmap = tmp_path / "map.json"
    cmap.write_text(json.dumps({"Dynamic": "Car"}))
    out = tmp_path / "out"
    assert (
        main(
            [
                "import",
                "lyft-kitti",
                str(root),
                "--out",
                str(out),
                "--track-list",
                str(tracks),
                "--class-map",
                str(cmap),
                "--copy",
                "--no-progress",
            ]
        )
        == 0
    )
    ds = KittiDataset(out)
    assert not ds.path("velodyne", ds.frame_ids[0]).is_symlink()
    names = {n for f in ds.frame_ids for n in read_labels(ds.path("label_2", f)).names}
    assert names <= {"Car"} and names
    m = ClassMap({"vehicle.car": "Car", "human.pedestrian.*": "Pedestrian", "animal": None, "*": "DontCare"})
    assert [m(n) for n in ("vehicle.car", "human.pedestrian.adult", "animal", "vehicle.bus")] == [
        "Car",
        "Pedestrian",
        None,
        "DontCare",
    ]


def test_bad_input(src, tmp_path, capsys):
    root, tracks, _, _ = src
    bad = tmp_path / "bad"
    tl, _, _ = write_lyft_kitti(world(), bad)
    frames = json.loads(tl.read_text())
    victim = f"{frames[1][3]:06d}"
    # An oxts line with the wrong count: an error naming the file, nothing written.
    (bad / "training" / "oxts" / f"{victim}.txt").write_text("1 2 3 4 5")
    with pytest.raises(ImportDataError, match=rf"oxts/{victim}.txt: an oxts line .* 6 values .* got 5"):
        import_dataset("lyft-kitti", bad, tmp_path / "o1", track_list=tl, progress=False)
    # --skip-bad leaves it out and says so.
    res = import_dataset("lyft-kitti", bad, tmp_path / "o2", track_list=tl, skip_bad=True, progress=False)
    assert victim in dict(res.skipped) and res.frames == sum(map(len, frames)) - 1
    # A non-rigid l2e matrix.
    (bad / "training" / "oxts" / f"{victim}.txt").write_text((root / "training" / "oxts" / f"{victim}.txt").read_text())
    m = np.load(bad / "training" / "l2e" / f"{victim}.npy")
    np.save(bad / "training" / "l2e" / f"{victim}.npy", m * 1.1)
    with pytest.raises(ImportDataError, match=rf"l2e/{victim}.npy .*not a rigid transform"):
        import_dataset("lyft-kitti", bad, tmp_path / "o3", track_list=tl, progress=False)
    np.save(bad / "training" / "l2e" / f"{victim}.npy", m)
    # The wrong turn (nuScenes variant) is caught by the calibration check, with a hint.
    with pytest.raises(ImportDataError, match=r"frame \d{6}: the pose .* disagrees .* matches without --kitti2nu"):
        import_dataset("lyft-kitti", bad, tmp_path / "o4", track_list=tl, kitti2nu=True, progress=False)
    # A traversal with one scan; a track list of the wrong shape.
    one = tmp_path / "one.json"
    one.write_text(json.dumps(frames + [[frames[0][0] + 10_000]]))
    with pytest.raises(ImportDataError, match="track 3: 1 scan"):
        import_dataset("lyft-kitti", bad, tmp_path / "o5", track_list=one, progress=False)
    wrong = tmp_path / "wrong.json"
    wrong.write_text(json.dumps({"a": 1}))
    with pytest.raises(ImportDataError, match="list of lists"):
        import_dataset("lyft-kitti", bad, tmp_path / "o6", track_list=wrong, progress=False)
    # A missing scan stops the import after reading the metadata, before any file is written.
    (bad / "training" / "velodyne" / f"{victim}.bin").unlink()
    assert (
        main(
            ["import", "lyft-kitti", str(bad), "--out", str(tmp_path / "o7"), "--track-list", str(tl), "--no-progress"]
        )
        == 2
    )
    assert f"velodyne/{victim}.bin" in capsys.readouterr().err
    assert not (tmp_path / "o7").exists()


def test_defective_scan_keeps_what_was_imported(tmp_path):
    root = tmp_path / "trunc"
    tl, _, _ = write_lyft_kitti(world(), root)
    frames = [f"{v:06d}" for t in json.loads(tl.read_text()) for v in t]
    vel = root / "training" / "velodyne" / f"{frames[-1]}.bin"
    good = vel.read_bytes()
    vel.write_bytes(good[:-6])  # truncated mid-point
    out = tmp_path / "out"
    with pytest.raises(
        ImportDataError,
        match=rf"(?s){frames[-1]}.bin: .* not a whole number of points.*already imported "
        "are kept",
    ):
        import_dataset("lyft-kitti", root, out, track_list=tl, progress=False)
    assert len(list((out / "poses").glob("*.txt"))) == len(frames) - 1
    vel.write_bytes(good)
    res = import_dataset("lyft-kitti", root, out, track_list=tl, progress=False)
    assert res.written == 1 and res.resumed == len(frames) - 1


def test_track_list_pickle_through_the_restricted_unpickler(tmp_path):
    pytest.importorskip("rote.utils.safe_pickle")
    root = tmp_path / "pk"
    tl, _, _ = write_lyft_kitti(world(), root, track_format="pickle")
    res = import_dataset("lyft-kitti", root, tmp_path / "out", track_list=tl, progress=False)
    assert res.traversals == 3

    class Evil:
        def __reduce__(self):
            return (print, ("owned",))

    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps([[0, 1], Evil()]))
    with pytest.raises(ImportDataError, match="evil.pkl"):
        import_dataset("lyft-kitti", root, tmp_path / "out2", track_list=evil, progress=False)
