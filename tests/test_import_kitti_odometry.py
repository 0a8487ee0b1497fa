"""`rote import kitti-odometry`: sequences/NN/{velodyne, calib.txt, poses.txt}."""

import numpy as np
import pytest
from _import_layouts import rot4, world, world_ppscores, write_kitti_odometry

from rote.apps.cli import main
from rote.data import KittiDataset
from rote.data.importers import ImportDataError, import_dataset
from rote.method.ppscore_job import run_ppscore_job


def _bias(angle_deg, shift):
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    m = rot4([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    m[:3, 3] = shift
    return m


def test_world_frame_poses_round_trip(tmp_path):
    src = tmp_path / "odo"
    write_kitti_odometry(world(), src, semantic=False)  # KITTI's poses/NN.txt
    out = tmp_path / "out"
    assert main(["import", "kitti-odometry", str(src), "--out", str(out), "--no-progress"]) == 0
    ds, truth = KittiDataset(out), KittiDataset(world())
    assert [len(t) for t in ds.traversals] == [len(t) for t in truth.traversals]
    assert [t.name for t in ds.traversals] == ["00", "01", "02"]
    for a, b in zip(ds.traversals.frames, truth.traversals.frames):
        p, q = ds.pose(a), truth.pose(b)
        assert np.abs(p[:3, :3] - q[:3, :3]).max() < 1e-9 and np.abs(p[:3, 3] - q[:3, 3]).max() < 1e-6
        assert np.array_equal(ds.points(a), truth.points(b))
    info = ds.traversals.extra["frame_info"][ds.traversals.frames[-1]]
    assert info["sequence"] == "02"
    # The PP-scores of the import are the world's.
    res = run_ppscore_job(out, mode="map", progress=False, report=False)
    want = world_ppscores(world())
    ids = dict(zip(ds.traversals.frames, truth.traversals.frames))
    assert len(res.scored) == len(want.scored)
    got = np.concatenate([np.load(res.output / f"{f}.npy") for f in res.scored])
    ref = np.concatenate([np.load(want.output / f"{ids[f]}.npy") for f in res.scored])
    assert np.mean(np.abs(got - ref) < 1e-3) >= 0.999


def test_per_sequence_frames_are_refused_then_aligned_by_icp(tmp_path):
    src = tmp_path / "odo"
    write_kitti_odometry(world(), src, per_sequence_frame=True)
    with pytest.raises(ImportDataError, match=r"start at the identity.*do not overlap in one world frame.*--align icp"):
        import_dataset("kitti-odometry", src, tmp_path / "no", progress=False)
    res = import_dataset("kitti-odometry", src, tmp_path / "icp", align="icp", progress=False)
    assert any("ICP 01 -> 00" in n for n in res.notes)
    ds, truth = KittiDataset(tmp_path / "icp"), KittiDataset(world())
    al = ds.traversals.extra["alignment"]
    assert set(al) == {"01", "02"} and all(a["fitness"] > 0.6 and a["rmse_m"] < 0.3 for a in al.values())
    # Relative poses across sequences are the world's (ICP to about a centimetre).
    f0, f1 = ds.traversals[0].frames[4], ds.traversals[1].frames[6]
    g0, g1 = truth.traversals[0].frames[4], truth.traversals[1].frames[6]
    rel = np.linalg.inv(ds.pose(f0)) @ ds.pose(f1)
    want = np.linalg.inv(truth.pose(g0)) @ truth.pose(g1)
    assert np.abs(rel[:3, 3] - want[:3, 3]).max() < 0.05 and np.abs(rel[:3, :3] - want[:3, :3]).max() < 2e-3


def test_poor_icp_fit_is_refused(tmp_path):
    src = tmp_path / "odo"
    # Sequence 02 is 40 m and 20 degrees off: too far for ICP from the given poses.
    write_kitti_odometry(world(), src, bias={2: _bias(20, [40.0, 25.0, 0.0])})
    with pytest.raises(ImportDataError, match="sequence 02: ICP onto sequence 00 fits poorly"):
        import_dataset("kitti-odometry", src, tmp_path / "out", align="icp", sequences=["00", "02"], progress=False)


def test_bad_input(tmp_path):
    src = tmp_path / "odo"
    seqs = write_kitti_odometry(world(), src)
    with pytest.raises(ImportDataError, match="sequence.*07.*not found"):
        import_dataset("kitti-odometry", src, tmp_path / "o1", sequences=["00", "07"], progress=False)
    poses = seqs / "01" / "poses.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ImportDataError, match=rf"01/poses.txt: {len(lines) - 1} poses for {len(lines)} scans"):
        import_dataset("kitti-odometry", src, tmp_path / "o2", progress=False)
    poses.write_text("\n".join(lines[:-1] + [lines[-1] + " 7"]) + "\n")
    with pytest.raises(ImportDataError, match=rf"01/poses.txt:{len(lines)}: a pose line has 12 values"):
        import_dataset("kitti-odometry", src, tmp_path / "o3", progress=False)
    poses.write_text("\n".join(lines) + "\n")
    calib = seqs / "00" / "calib.txt"
    calib.write_text("\n".join(ln for ln in calib.read_text().splitlines() if not ln.startswith("Tr")) + "\n")
    with pytest.raises(ImportDataError, match=r"00/calib.txt: no Tr"):
        import_dataset("kitti-odometry", src, tmp_path / "o4", progress=False)
    with pytest.raises(ImportDataError, match="no sequences/ folder"):
        import_dataset("kitti-odometry", tmp_path, tmp_path / "o5", progress=False)
