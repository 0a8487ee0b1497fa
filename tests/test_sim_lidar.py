"""The simulated LiDAR (ray casting, noise, ground truth) and per-scan labels."""

import dataclasses

import numpy as np
import pytest

from rote.sim import ScanSimulator, World, get_preset
from rote.sim import objects as obj
from rote.sim.lidar import Lidar, make_layer
from rote.sim.presets import LidarSpec

SPEC = LidarSpec(
    elevations_deg=(5.0, 0.0, -5.0, -10.0, -20.0),
    azimuth_steps=720,
    max_range=100.0,
    min_range=1.0,
    range_noise=0.0,
    dropout=0.0,
    height=1.8,
)


def ground_layer(z=0.0, half=500.0):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]], float)
    return make_layer(v, np.array([[0, 1, 2], [0, 2, 3]]), np.array([1, 1]), np.array([0, 0]), np.array([0.2, 0.2]))


def sensor_pose(x=0.0, y=0.0, yaw=0.0, h=1.8):
    pose = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:3, 3] = [x, y, h]
    return pose


def test_rays_follow_the_beam_table():
    lidar = Lidar(SPEC)
    d = lidar.directions(0.3)
    assert d.shape == (720 * 5, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    el = np.degrees(np.arcsin(d[:, 2])).reshape(720, 5)
    np.testing.assert_allclose(el, np.broadcast_to(SPEC.elevations_deg, (720, 5)), atol=1e-9)
    az = lidar.azimuths(0.3)
    assert az.min() > -np.pi - 1e-12 and az.max() <= np.pi
    np.testing.assert_allclose(np.diff(np.unwrap(az)), 2 * np.pi / 720)


def test_flat_ground_ranges_are_exact_without_noise():
    lidar = Lidar(SPEC)
    dirs = lidar.directions(0.0)
    pose = sensor_pose(10, -4, 0.7)
    hits = lidar.cast([ground_layer()], pose, dirs)
    scan = lidar.measure(hits, dirs, np.random.default_rng(0))
    el = np.radians(np.array(SPEC.elevations_deg))
    want = np.where(el < 0, 1.8 / np.sin(-np.where(el < 0, el, 1)), np.inf)
    t = hits.t.reshape(720, 5)
    np.testing.assert_allclose(t[:, 2:], np.broadcast_to(want[2:], (720, 3)), rtol=1e-5)
    assert np.isinf(t[:, :2]).all()  # beams at or above the horizon see nothing
    # Points in the sensor frame lie on the ground plane z = -h.
    np.testing.assert_allclose(scan.points[:, 2], -1.8, atol=1e-4)
    assert len(scan.points) == 720 * 3 and (scan.cls == 1).all() and (scan.instance == 0).all()
    assert ((scan.points[:, 3] >= 0) & (scan.points[:, 3] <= 1)).all()


def test_noise_range_limits_and_dropout():
    spec = dataclasses.replace(SPEC, range_noise=0.05, dropout=0.2, max_range=15.0)
    lidar = Lidar(spec)
    dirs = lidar.directions(0.0)
    hits = lidar.cast([ground_layer()], sensor_pose(), dirs)
    scan = lidar.measure(hits, dirs, np.random.default_rng(1))
    r = np.linalg.norm(scan.points[:, :3], axis=1)
    err = r - hits.t[scan.ray]
    assert err.std() == pytest.approx(0.05, rel=0.15) and abs(err.mean()) < 0.01
    assert r.max() <= 15.0
    possible = np.flatnonzero(np.isfinite(hits.t) & (hits.t < 14.8))
    kept = np.isin(possible, scan.ray).mean()
    dark = hits.reflectivity * (0.3 + 0.7 * hits.cos_incidence) < 0.05
    p_drop = 0.2 * (1 + 4 * (hits.t / 15.0) ** 2) * np.where(dark, 2, 1)
    assert kept == pytest.approx(np.mean(1 - np.minimum(p_drop[possible], 1)), abs=0.03)
    again = lidar.measure(hits, dirs, np.random.default_rng(1))
    np.testing.assert_array_equal(again.points, scan.points)


def test_each_return_knows_what_it_hit():
    lidar = Lidar(SPEC)
    dirs = lidar.directions(0.0)
    mesh, size = obj.car_mesh((4.0, 1.8, 1.5), np.random.default_rng(2))
    car = obj.transform(mesh, 12.0, 0.0, 0.3)
    layer = make_layer(
        car.vertices,
        car.triangles,
        np.full(car.num_triangles, 10),
        np.full(car.num_triangles, 7),
        np.full(car.num_triangles, 0.5),
    )
    pose = sensor_pose()
    hits = lidar.cast([ground_layer(), layer], pose, dirs)
    scan = lidar.measure(hits, dirs, np.random.default_rng(0))
    on_car = scan.instance == 7
    assert on_car.sum() > 10 and (scan.cls[on_car] == 10).all() and (scan.cls[~on_car] == 1).all()
    # Car returns lie inside its box (world frame = sensor frame shifted up by h).
    p = scan.points[on_car, :3].astype(float) + [0, 0, 1.8]
    c, s = np.cos(0.3), np.sin(0.3)
    lx = c * (p[:, 0] - 12) + s * p[:, 1]
    ly = -s * (p[:, 0] - 12) + c * p[:, 1]
    assert (np.abs(lx) <= 2.0 + 1e-3).all() and (np.abs(ly) <= 0.9 + 1e-3).all()
    assert (p[:, 2] >= -1e-3).all() and (p[:, 2] <= 1.5 + 1e-3).all()


@pytest.fixture(scope="module")
def sim():
    p = get_preset("kitti-like", route_length=60.0, traversals=1)
    return ScanSimulator(World(p, 0))


def _label_case(sim, placements, walls=()):
    """Labels for cars placed by hand (no town): [(instance, x, y, heading)],
    with walls (x0, x1, y0, y1, height) as occluders."""
    rng = np.random.default_rng(3)
    cand, meshes = [], [(obj.cuboid(*w[:4], 0.0, w[4]), 0) for w in walls]
    for inst, x, y, hd in placements:
        mesh, size = obj.car_mesh((4.0, 1.7, 1.5), rng)
        world = obj.transform(mesh, x, y, hd)
        cand.append((inst, 10, np.array([x, y]), hd, size, world, 0.0))
        meshes.append((world, inst))
    merged = obj.merge([m for m, _ in meshes])
    inst = np.concatenate([np.full(m.num_triangles, i) for m, i in meshes])
    layer = make_layer(merged.vertices, merged.triangles, np.full(len(inst), 10), inst, np.full(len(inst), 0.5))
    pose = sensor_pose(h=sim.preset.lidar.height)
    dirs = sim.lidar.directions(0.0)
    hits = sim.lidar.cast([ground_layer(), layer], pose, dirs)
    labels, ids = sim._labels(cand, pose, 0.0, hits.instance)
    return {int(i): k for k, i in enumerate(ids)}, labels


def test_labels_occlusion_truncation_and_field_of_view(sim):
    where, labels = _label_case(
        sim,
        [
            (1, 10.0, 0.0, 0.0),  # in plain view
            (2, 30.0, -8.0, 0.0),  # behind the wall: hidden
            (3, 30.0, -4.6, 0.0),  # half behind the wall
            (4, 12.0, 11.0, 0.0),  # at the left edge of the image
            (5, -15.0, 0.0, 0.0),  # behind the sensor
            (6, 30.0, 4.0, 1.0),  # in view, turned
        ],
        walls=[(20.0, 20.5, -12.0, -3.0, 3.0)],
    )
    assert 2 not in where and 5 not in where
    assert {1, 3, 4, 6} <= set(where)
    assert labels.occluded[where[1]] == 0 and labels.occluded[where[6]] == 0
    assert labels.occluded[where[3]] >= 1
    assert labels.truncated[where[4]] > 0.05 and labels.truncated[where[1]] == 0
    b = labels.bbox
    assert (b[:, 0] >= 0).all() and (b[:, 2] <= 1241).all() and (b[:, 1] >= 0).all() and (b[:, 3] <= 374).all()
    # Camera frame: forward distance is z, bottom centre at the ground (y = camera height).
    loc = labels.location[where[1]]
    assert loc[2] == pytest.approx(10.0 - 0.27, abs=0.01) and loc[0] == pytest.approx(0.0, abs=0.01)
    assert loc[1] == pytest.approx(sim.preset.lidar.height - 0.08, abs=0.01)
    np.testing.assert_allclose(labels.dimensions[where[1]], [1.5, 1.7, 4.0], atol=1e-9)
    assert labels.rotation_y[where[6]] == pytest.approx(-1.0 - np.pi / 2, abs=1e-6)
    # alpha = rotation_y - atan2(x, z) of the location
    k = where[6]
    want = labels.rotation_y[k] - np.arctan2(labels.location[k, 0], labels.location[k, 2])
    assert np.cos(labels.alpha[k] - want) == pytest.approx(1.0)
