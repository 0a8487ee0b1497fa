"""`rote import nuscenes / lyft / ithaca365`: the nuScenes-style JSON tables."""

import json

import numpy as np
import pytest
from _import_layouts import FLAVOUR_K, sensor_to_ego, world, world_ppscores, write_tables

from rote.apps.cli import main
from rote.data import KittiDataset
from rote.data.importers import ImportDataError, import_dataset
from rote.method.ppscore_job import run_ppscore_job


@pytest.fixture(scope="module", params=["nuscenes", "lyft", "ithaca365"])
def tables(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(request.param) / "src"
    sd, samples = write_tables(world(), root, request.param)
    return request.param, root, sd, samples


def _box_close(a, b):
    d = (a[6] - b[6] + np.pi) % (2 * np.pi) - np.pi
    return np.allclose(a[:6], b[:6], atol=0.02) and abs(d) < 0.02


def test_keyframes_poses_and_labels(tables, tmp_path):
    flavour, root, sd, samples = tables
    out = tmp_path / "out"
    res = import_dataset(flavour, root, out, progress=False)
    ds, truth = KittiDataset(out), KittiDataset(world())
    keys = [f for t in truth.traversals for f in t.frames if samples[f]]
    assert res.frames == len(keys) and res.traversals == 3
    info = ds.traversals.extra["frame_info"]
    by_sample = {v["sample_token"]: f for f, v in info.items()}
    for g in keys:
        f = by_sample[samples[g]]
        p, q = ds.pose(f), truth.pose(g)
        assert np.abs(p[:3, :3] - q[:3, :3]).max() < 1e-6 and np.abs(p[:3, 3] - q[:3, 3]).max() < 1e-4
        assert np.allclose(ds.points(f), truth.points(g), atol=1e-4)
    # Labels round trip (as LiDAR boxes; the camera differs).
    g = max(keys, key=lambda f: len(truth.labels(f)))
    f = by_sample[samples[g]]
    a, na = ds.boxes(f)
    b, nb = truth.boxes(g)
    assert len(a) == len(b) > 0 and sorted(na) == sorted(nb)
    for box in b:
        assert any(_box_close(box, x) for x in a)
    if flavour == "ithaca365":
        assert ds.path("velodyne", f).is_symlink()  # already rote's format
        assert info[f]["location_token"].startswith("loc") and info[f]["pos_type"] == 56
    else:
        assert not ds.path("velodyne", f).is_symlink()
    # Ego positions are the ego poses, a lever arm away from the sensor.
    ego = np.array(ds.traversals.extra["ego"][1])
    assert np.allclose(
        np.linalg.norm(ego[:, :2] - ds.traversals[1].positions[:, :2], axis=1),
        np.linalg.norm(sensor_to_ego(1, flavour)[:2, 3]),
        atol=0.05,
    )


def test_sweeps_give_the_worlds_ppscores(tables, tmp_path):
    flavour, root, sd, _ = tables
    out = tmp_path / "out"
    assert main(["import", flavour, str(root), "--out", str(out), "--sweeps", "--no-progress"]) == 0
    ds, truth = KittiDataset(out), KittiDataset(world())
    assert [len(t) for t in ds.traversals] == [len(t) for t in truth.traversals]
    ids = dict(zip(ds.traversals.frames, truth.traversals.frames))
    res = run_ppscore_job(out, mode="map", progress=False, report=False)
    want = world_ppscores(world())
    assert len(res.scored) == len(want.scored)
    got = np.concatenate([np.load(res.output / f"{f}.npy") for f in res.scored])
    ref = np.concatenate([np.load(want.output / f"{ids[f]}.npy") for f in res.scored])
    assert np.mean(np.abs(got - ref) < 1e-3) >= 0.999


def test_bad_tables(tmp_path):
    root = tmp_path / "lyft"
    write_tables(world(), root, "lyft")
    tdir = root / "train_data"
    # Lyft may lack the annotation tables: no labels, a note.
    for t in ("sample_annotation", "instance"):
        (tdir / f"{t}.json").rename(tdir / f"{t}.json.off")
    res = import_dataset("lyft", root, tmp_path / "nolab", progress=False)
    assert not (tmp_path / "nolab" / "label_2").exists() and "no labels" in res.notes[0]
    for t in ("sample_annotation", "instance"):
        (tdir / f"{t}.json.off").rename(tdir / f"{t}.json")
    # A 4-column Lyft scan: named, and left out with --skip-bad.
    sdrows = json.loads((tdir / "sample_data.json").read_text())
    victim = next(
        r
        for r in sdrows
        if r["is_key_frame"] and r["filename"].startswith("lidar/") and "_lidar1_1002" in r["filename"]
    )
    path = root / victim["filename"]
    good = path.read_bytes()
    pts = np.frombuffer(good, "<f4").reshape(-1, 5)[:, :4]
    pts.astype("<f4").tofile(path)
    with pytest.raises(
        ImportDataError,
        match=rf"(?s){victim['filename']}: 4 columns per point instead of Lyft's 5.*"
        r"--skip-bad",
    ):
        import_dataset("lyft", root, tmp_path / "o1", progress=False)
    res = import_dataset("lyft", root, tmp_path / "o1", skip_bad=True, progress=False)
    assert len(res.skipped) == 1 and "4 columns" in res.skipped[0][1]
    path.write_bytes(good)
    res = import_dataset("lyft", root, tmp_path / "o1", skip_bad=True, progress=False)  # fixed: resumed
    assert res.written == 1 and not res.skipped
    # A token that does not resolve; a missing table.
    rows = json.loads((tdir / "ego_pose.json").read_text())
    (tdir / "ego_pose.json").write_text(json.dumps(rows[1:]))
    with pytest.raises(
        ImportDataError,
        match=rf"sample_data.json: sample_data {sdrows[0]['token']}: ego_pose token "
        r"'ep0_0' does not resolve",
    ):
        import_dataset("lyft", root, tmp_path / "o2", progress=False)
    (tdir / "ego_pose.json").unlink()
    with pytest.raises(ImportDataError, match=r"missing table\(s\) ego_pose.json"):
        import_dataset("lyft", root, tmp_path / "o3", progress=False)


def test_nuscenes_needs_the_annotation_tables(tmp_path):
    root = tmp_path / "nus"
    write_tables(world(), root, "nuscenes")
    (root / "v1.0-test" / "category.json").unlink()
    with pytest.raises(ImportDataError, match=r"missing table\(s\) category.json"):
        import_dataset("nuscenes", root, tmp_path / "o", progress=False)


def test_devkits_agree(tables, tmp_path):
    """Where the official devkits are installed, they read the same synthetic
    tables to the same points and sensor-frame boxes as the importer."""
    from pathlib import Path

    flavour, root, sd, samples = tables
    if flavour == "nuscenes":
        nus = pytest.importorskip("nuscenes.nuscenes")
        from nuscenes.utils.data_classes import LidarPointCloud

        db = nus.NuScenes(version="v1.0-test", dataroot=str(root), verbose=False)
        as_path = str
    elif flavour == "lyft":
        lyft = pytest.importorskip("lyft_dataset_sdk.lyftdataset")
        from lyft_dataset_sdk.utils.data_classes import LidarPointCloud

        db = lyft.LyftDataset(data_path=str(root), json_path=str(root / "train_data"), verbose=False)
        as_path = Path  # the Lyft SDK needs a Path
    else:
        pytest.skip("the Ithaca365 devkit is not on PyPI (and its HEAD does not load)")
    out = tmp_path / "out"
    import_dataset(flavour, root, out, progress=False)
    ds = KittiDataset(out)
    by_sd = {v["sample_data_token"]: f for f, v in ds.traversals.extra["frame_info"].items()}
    kinv = np.round(np.linalg.inv(FLAVOUR_K[flavour]))
    for tok in [t for f, t in sd.items() if samples[f]][::5]:
        f = by_sd[tok]
        path, boxes, _ = db.get_sample_data(tok)
        pc = LidarPointCloud.from_file(as_path(path))
        xyz = pc.points[:3].T @ kinv[:3, :3].T
        assert np.allclose(xyz, ds.points(f)[:, :3], atol=1e-5)
        ours, _ = ds.boxes(f)
        for box in boxes:
            r = kinv[:3, :3] @ box.rotation_matrix
            w, l, h = box.wlh
            theirs = np.array([*(kinv[:3, :3] @ box.center), l, w, h, np.arctan2(r[1, 0], r[0, 0])])
            assert any(_box_close(theirs, x) for x in ours)
