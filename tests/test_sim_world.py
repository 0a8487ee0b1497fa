"""The simulated town: presets, route, static layout, road users (rote.sim)."""

import dataclasses

import numpy as np
import pytest
from shapely.geometry import Polygon

from rote.sim import WORLD_PRESETS, World, get_preset
from rote.sim import objects as obj
from rote.sim.world import EGO_SIZE, STATIC, WRAP, _footprint, _overlap


def tiny(name="lyft-like", **kw):
    return get_preset(name, route_length=kw.pop("route_length", 120.0), traversals=kw.pop("traversals", 3), **kw)


def test_presets_describe_the_domains():
    k, ly, it = WORLD_PRESETS["kitti-like"], WORLD_PRESETS["lyft-like"], WORLD_PRESETS["ithaca-like"]
    assert (k.lidar.num_beams, ly.lidar.num_beams, it.lidar.num_beams) == (64, 40, 128)
    assert k.lidar.height == pytest.approx(1.73) and ly.lidar.height > k.lidar.height
    assert k.car.mean == pytest.approx((3.9, 1.6, 1.56))
    assert ly.car.mean == pytest.approx((4.7, 1.9, 1.7))
    assert ly.traffic.pedestrians_per_100m > k.traffic.pedestrians_per_100m
    assert ly.traffic.cyclists_per_km > k.traffic.cyclists_per_km
    assert all(p.traversals == 5 for p in WORLD_PRESETS.values())
    # Beam tables: HDL-64E spans +2..-24.9 degrees.
    assert max(k.lidar.elevations_deg) == pytest.approx(2.0) and min(k.lidar.elevations_deg) == pytest.approx(-24.9)


def test_get_preset_errors():
    with pytest.raises(ValueError, match="unknown preset 'nuscenes-like'; known: kitti-like"):
        get_preset("nuscenes-like")
    with pytest.raises(ValueError, match="unknown preset field"):
        get_preset("lyft-like", beams=32)
    with pytest.raises(ValueError, match="traversals must be a positive integer"):
        get_preset("lyft-like", traversals=0)
    with pytest.raises(ValueError, match="route_length must be at least 20"):
        get_preset("lyft-like", route_length=5)
    for bad in (2e6, 10**30, float("nan"), "500"):
        with pytest.raises(ValueError, match="route_length must be"):
            get_preset("lyft-like", route_length=bad)
    p = WORLD_PRESETS["lyft-like"]
    with pytest.raises(ValueError, match="dropout"):
        get_preset(p, lidar=dataclasses.replace(p.lidar, dropout=1.5))
    with pytest.raises(ValueError, match="ego_speed"):
        get_preset(p, ego_speed=(5.0, 2.0))


@pytest.mark.parametrize("name", sorted(WORLD_PRESETS))
def test_route_is_a_smooth_staircase(name):
    w = World(tiny(name, route_length=400.0))
    r = w.route
    assert r.length == pytest.approx(400.0, abs=0.5)
    assert (np.diff(r.s) > 0).all() and np.diff(r.s).max() < 0.2
    assert (np.diff(r.xy[:, 0]) > -1e-9).all() and (np.diff(r.xy[:, 1]) > -1e-9).all()  # east / north only
    assert np.abs(np.diff(r.heading)).max() < 0.02  # rounded corners, no jumps
    assert r.xy[-1, 1] > 0  # it turned north at least once
    x0, x1, y0, y1 = w.bounds
    assert x0 < r.xy[:, 0].min() - 50 and x1 > r.xy[:, 0].max() + 50  # blocks on every side


def test_layout_is_deterministic_and_seeded():
    a, b, c = World(tiny(), 0), World(tiny(), 0), World(tiny(), 1)
    sa, sb, sc = a.static_scene(), b.static_scene(), c.static_scene()
    np.testing.assert_array_equal(sa.vertices, sb.vertices)
    np.testing.assert_array_equal(sa.tri_class, sb.tri_class)
    assert sa.vertices.shape != sc.vertices.shape or not np.array_equal(sa.vertices, sc.vertices)
    # Another preset is another city.
    k = World(tiny("kitti-like"), 0)
    assert k.bounds != a.bounds or k.static_scene().vertices.shape != sa.vertices.shape
    classes = set(np.unique(sa.tri_class).tolist())
    assert {1, 2, 3, 5, 6, 7} <= classes  # road, sidewalk, building, pole, vegetation, terrain


def test_persistent_parked_cars_stay_and_others_are_resampled():
    w = World(tiny(traversals=3, route_length=300.0), 0)
    assert w.num_persistent > 0
    ids = {c.instance for c in w.persistent}
    assert ids == set(range(1, w.num_persistent + 1))
    # Persistent cars are part of the static triangles (identical in every traversal).
    st = w.static_scene()
    assert set(np.unique(st.tri_instance[st.tri_class == 10]).tolist()) == ids
    parked = []
    for t in range(3):
        m = w.traversal(t).movers
        assert not (set(m.instance.tolist()) & ids)
        sel = np.array([c == "parked" for c in m.category])
        parked.append({tuple(np.round(xy, 1)) for xy in m.origin[sel]})
    assert parked[0] != parked[1] and parked[1] != parked[2]
    assert len(parked[0] & parked[1]) < 0.2 * len(parked[0])


def test_traversals_differ_and_poses_are_rigid():
    w = World(tiny(), 0)
    plans = [w.traversal(t) for t in range(3)]
    assert len({round(p.speed, 3) for p in plans}) == 3
    assert len({round(p.lateral, 4) for p in plans}) == 3
    for p in plans:
        spacing = np.linalg.norm(np.diff(p.xy, axis=0), axis=1)
        np.testing.assert_allclose(spacing, p.speed * w.preset.scan_interval, rtol=0.02)
        pose = p.pose(3)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
        assert pose[2, 3] == pytest.approx(w.preset.lidar.height)
        # The ego stays in its lane: within 3 m of the route's centre line.
        d = np.min(np.linalg.norm(p.xy[:, None] - w.route.xy[None, ::20], axis=2), axis=1)
        assert d.max() < 3.0
    again = w.traversal(1)
    np.testing.assert_array_equal(again.xy, plans[1].xy)
    np.testing.assert_array_equal(again.movers.origin, plans[1].movers.origin)


def test_road_users_move_and_never_overlap():
    w = World(tiny(route_length=250.0), 0)
    plan = w.traversal(0)
    m = plan.movers
    cats = set(m.category)
    assert {"moving", "parked", "walking", "standing", "crossing"} <= cats
    assert {10, 11, 12} <= set(m.cls.tolist())
    moved = 0
    for k in range(0, len(plan) - 1, 4):
        s0, s1 = plan.objects_at(k, 80.0), plan.objects_at(k + 1, 80.0)
        polys = [Polygon(_footprint(xy, h, m.size[i, :2])) for i, xy, h in zip(s0.index, s0.xy, s0.heading)]
        ego = Polygon(_footprint(plan.xy[k], plan.heading[k], np.array(EGO_SIZE)))
        for a in range(len(polys)):
            assert polys[a].intersection(ego).area < 1e-9
            for b in range(a + 1, len(polys)):
                assert polys[a].intersection(polys[b]).area < 1e-9
        common = np.intersect1d(s0.index, s1.index)
        pos0 = dict(zip(s0.index.tolist(), s0.xy))
        pos1 = dict(zip(s1.index.tolist(), s1.xy))
        for i in common:
            step = np.linalg.norm(pos1[i] - pos0[i])
            if m.kind[i] == STATIC:
                assert step == 0
            elif m.kind[i] == WRAP and step < 50:  # (wrap-around jumps aside)
                assert step == pytest.approx(m.speed[i] * w.preset.scan_interval, rel=0.05)
                moved += 1
    assert moved > 10


def test_separating_axis_matches_shapely():
    rng = np.random.default_rng(0)
    for _ in range(300):
        a = _footprint(rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 5, 2))
        b = _footprint(rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 5, 2))
        inter = Polygon(a).intersection(Polygon(b)).area
        if inter > 1e-6 or inter == 0:
            assert _overlap(a, b) == (inter > 0)


@pytest.mark.parametrize("maker", ["car", "pedestrian", "cyclist"])
def test_object_meshes_fill_their_boxes(maker):
    rng = np.random.default_rng(1)
    size = {"car": (4.5, 1.8, 1.55), "pedestrian": (0.8, 0.7, 1.75), "cyclist": (1.76, 0.6, 1.73)}[maker]
    mesh, box = getattr(obj, f"{maker}_mesh")(size, rng)
    v = mesh.vertices
    np.testing.assert_allclose(box, size, atol=1e-9)  # the box is the requested size
    assert (np.abs(v[:, 0]) <= box[0] / 2 + 1e-9).all() and (np.abs(v[:, 1]) <= box[1] / 2 + 1e-9).all()
    assert v[:, 2].min() == pytest.approx(0.0) and v[:, 2].max() == pytest.approx(box[2])
    assert mesh.triangles.max() < len(v)
    if maker == "car":
        top = v[v[:, 2] > 0.95 * box[2]]
        assert np.ptp(top[:, 1]) < 0.9 * box[1] and np.ptp(top[:, 0]) < 0.7 * box[0]  # a cabin, not a box


def test_the_world_presets_under_their_old_name():
    import rote.sim
    import rote.sim.presets

    for module in (rote.sim, rote.sim.presets):
        with pytest.warns(DeprecationWarning, match="PRESETS is deprecated.*WORLD_PRESETS"):
            assert module.PRESETS is WORLD_PRESETS
