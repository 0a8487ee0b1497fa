"""Property-based tests (hypothesis) of the neighbour searches, PP-scores and
traversal aggregation against the brute-force references of
tests/_references.py.

Inputs are drawn to hit the hard cases on purpose: lattices whose step
divides the radius (points exactly at the radius, in float32 and float64
alike), duplicated points, empty clouds and empty traversals, a single
non-empty traversal, and coordinates near 1e4 and 1e6 (where the float32
spacing is 1/1024 and 1/16 m). Counts and indices must be exactly the
reference's; PP-scores within 1e-6 (float32 output).

Profiles: tests/conftest.py ("short" in CI, ROTE_HYPOTHESIS=long for 100x).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
import torch  # noqa: E402
from _references import (  # noqa: E402  # noqa: E402
    ref_ball_query,
    ref_counts,
    ref_entropy,
    ref_fps,
    ref_knn,
    ref_lists,
    ref_three_nn,
    ref_transform,
    ref_voxel,
    ref_within,
)
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

import rote  # noqa: E402
from rote.geometry import ops  # noqa: E402


def examples(share: float):
    """`share` of the profile's max_examples (100 short, 10,000 long)."""
    return settings(max_examples=max(1, round(settings.default.max_examples * share)))


# ------------------------------------------------------------------ strategies

# Offsets where float32 still holds a 1/8 m lattice exactly (1e6: spacing 1/16).
OFFSETS = [0.0, -3.5, 1e4, -1e4, 1e6, -1e6]
STEPS = [0.125, 0.25, 0.5]


def coords(n, elements, dtype=np.int64):
    return hnp.arrays(dtype, (n, 3), elements=elements)


def picks(n, max_size):
    """Row indices into an array of n rows (for duplicates)."""
    return hnp.arrays(np.int64, st.integers(0, max_size), elements=st.integers(0, max(n - 1, 0)))


@st.composite
def lattice_setup(draw, max_points=60, max_queries=30):
    """(points, queries, radius): points on a lattice of step s around an
    offset, the radius a whole number of steps (3-4-5 and 2-2-1 ties included),
    with duplicates."""
    step = draw(st.sampled_from(STEPS))
    offset = np.array(draw(st.tuples(*[st.sampled_from(OFFSETS)] * 3)))
    k = draw(st.sampled_from([1, 2, 3, 4, 5]))
    pts = draw(st.integers(0, max_points).flatmap(lambda n: coords(n, st.integers(-6, 6)))).astype(np.float64)
    if len(pts) and draw(st.booleans()):  # duplicates
        pts = np.concatenate([pts, pts[draw(picks(len(pts), 20))]])
    q = draw(st.integers(0, max_queries).flatmap(lambda m: coords(m, st.integers(-6, 6)))).astype(np.float64)
    if draw(st.booleans()):
        q = q + 0.5  # half-step queries: ties on other distances
    p32 = (pts * step + offset).astype(np.float32)
    q32 = (q * step + offset).astype(np.float32)
    assert np.array_equal(p32.astype(np.float64), pts * step + offset)  # the lattice is exact
    return p32, q32, k * step


finite32 = st.floats(-4.0, 4.0, allow_nan=False, width=32)


@st.composite
def float_setup(draw, max_points=60, max_queries=30):
    """(points, queries, radius): arbitrary float32 coordinates in a 8 m cube
    around an offset, queries partly the points themselves and points one
    float32 ulp away."""
    offset = np.float64(draw(st.sampled_from(OFFSETS)))
    pts = draw(st.integers(0, max_points).flatmap(lambda n: coords(n, finite32, np.float32)))
    pts = (pts.astype(np.float64) + offset).astype(np.float32)
    if len(pts) and draw(st.booleans()):
        pts = np.concatenate([pts, pts[draw(picks(len(pts), 10))]])
    q = draw(st.integers(0, max_queries).flatmap(lambda m: coords(m, finite32, np.float32)))
    q = (q.astype(np.float64) + offset).astype(np.float32)
    if len(pts):
        own = pts[draw(picks(len(pts), 10))]
        q = np.concatenate([q, own, np.nextafter(own, np.float32(np.inf))]).astype(np.float32)
    radius = draw(st.sampled_from([0.3, 0.05, 1.0, 2.5]) | st.floats(1e-3, 5.0))
    return pts, q, float(radius)


cloud_setup = lattice_setup() | float_setup()


# ------------------------------------------------------------------ RadiusGrid and KDTree


@examples(0.5)
@given(cloud_setup, st.booleans())
def test_radius_grid_counts_and_searches(setup, keep_indices):
    p, q, r = setup
    want = ref_within(p, q, r)
    grid = rote.RadiusGrid(p, r, keep_indices=keep_indices, num_threads=1)
    assert len(grid) == len(p)
    np.testing.assert_array_equal(grid.count(q, num_threads=1), want.sum(axis=1))
    if keep_indices:
        got = grid.search(q, num_threads=1)
        assert len(got) == len(q)
        for g, w in zip(got, ref_lists(want)):
            np.testing.assert_array_equal(g, w)


@examples(0.4)
@given(cloud_setup, st.integers(1, 8), st.integers(1, 5), st.data())
def test_kdtree_radius_and_knn(setup, k, leaf_size, data):
    p, q, r = setup
    tree = rote.KDTree(p, leaf_size=leaf_size, num_threads=1)
    np.testing.assert_array_equal(tree.count_radius(q, r, num_threads=1), ref_within(p, q, r).sum(axis=1))
    # Per-query radii: 0, the tie radius and random ones.
    radii = data.draw(hnp.arrays(np.float64, len(q), elements=st.sampled_from([0.0, r, 2 * r]) | st.floats(0, 3 * r)))
    want = ref_within(p, q, radii)
    np.testing.assert_array_equal(tree.count_radius(q, radii, num_threads=1), want.sum(axis=1))
    for g, w in zip(tree.search_radius(q, radii, num_threads=1), ref_lists(want)):
        np.testing.assert_array_equal(g, w)
    idx, dist = tree.knn(q, k, num_threads=1)
    want_idx, want_dist = ref_knn(p, q, k)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_array_equal(dist, want_dist)


# ------------------------------------------------------------------ PP-scores


@st.composite
def traversal_setup(draw):
    """(queries, traversals, radius) with 2-5 traversals, some empty, from
    one lattice or float cloud (so the traversals overlap and tie)."""
    p, q, r = draw(cloud_setup)
    T = draw(st.integers(2, 5))
    owner = draw(hnp.arrays(np.int64, len(p), elements=st.integers(0, T - 1)))
    if draw(st.booleans()):
        owner[:] = 0  # every point in one traversal, the others empty
    travs = [p[owner == t] for t in range(T)]
    if len(p) and draw(st.booleans()):
        travs[draw(st.integers(0, T - 1))] = p.copy()  # a traversal that repeats all the points
    return q, travs, r


@examples(0.5)
@given(traversal_setup())
def test_ppscore_counts_and_scores(setup):
    q, travs, r = setup
    want_counts = ref_counts(q, travs, r)
    want_tau = ref_entropy(want_counts)
    index = rote.TraversalIndex(travs, r, num_threads=1)
    counts = index.counts(q, num_threads=1)
    assert counts.dtype == np.int32 and counts.shape == (len(q), len(travs))
    np.testing.assert_array_equal(counts, want_counts)
    tau = index.ppscore(q, num_threads=1)
    assert tau.dtype == np.float32 and tau.shape == (len(q),)
    np.testing.assert_allclose(tau, want_tau, rtol=0, atol=1e-6)
    assert ((tau >= 0) & (tau <= 1)).all()
    # Occupied in at most one traversal: exactly 0 (no rounding residue).
    np.testing.assert_array_equal(tau[(want_counts > 0).sum(axis=1) <= 1], 0.0)
    np.testing.assert_array_equal(rote.compute_ppscore(q, travs, r), tau)  # default threads: the same
    np.testing.assert_array_equal(rote.entropy_score(counts), tau)


count_matrices = st.tuples(st.integers(0, 30), st.integers(2, 6)).flatmap(
    lambda shape: hnp.arrays(np.int64, shape, elements=st.sampled_from([0, 1, 2, 7]) | st.integers(0, 2**31 - 1))
)


@examples(0.3)
@given(count_matrices)
def test_entropy_score_matches_reference(counts):
    got = rote.entropy_score(counts)
    assert got.dtype == np.float32 and got.shape == (len(counts),)
    np.testing.assert_allclose(got, ref_entropy(counts), rtol=0, atol=1e-6)
    equal = (counts == counts[:, :1]).all(axis=1) & (counts[:, 0] > 0)
    np.testing.assert_allclose(got[equal], 1.0, rtol=0, atol=1e-6)  # equally occupied everywhere


@examples(0.1)
@given(cloud_setup)
def test_ppscore_needs_two_traversals(setup):
    p, q, r = setup
    for travs in ([], [p]):
        with pytest.raises(ValueError, match="at least 2 traversals"):
            rote.TraversalIndex(travs, r)
        with pytest.raises(ValueError, match="at least 2 traversals"):
            rote.compute_ppscore(q, travs, r)


# ------------------------------------------------------------------ rote.geometry.ops point ops


@examples(0.3)
@given(cloud_setup, st.integers(1, 8), st.integers(1, 10))
def test_point_ops_match_reference(setup, nsample, npoint):
    """furthest_point_sample, ball_query and three_nn (torch tensors) against
    the float64 loops; empty clouds are refused by name."""
    p, q, r = setup
    xyz, new_xyz = torch.from_numpy(p), torch.from_numpy(q)
    if len(p) == 0:
        with pytest.raises(ValueError, match="xyz is empty"):
            ops.furthest_point_sample(xyz, 1)
        return
    n = min(npoint, len(p))
    assert torch.equal(ops.furthest_point_sample(xyz, n, num_threads=1), ref_fps(xyz, n))
    if len(q) == 0:
        return
    idx, found = ops.ball_query(xyz, new_xyz, r, nsample, num_threads=1)
    want_idx, want_found = ref_ball_query(xyz, new_xyz, r, nsample)
    assert torch.equal(idx, want_idx) and torch.equal(found, want_found)
    dist, nn = ops.three_nn(new_xyz, xyz, num_threads=1)
    want_dist, want_nn = ref_three_nn(new_xyz, xyz)
    assert torch.equal(nn, want_nn) and torch.equal(dist, want_dist)


# ------------------------------------------------------------------ NaN and inf refused

BAD_VALUES = [np.nan, np.inf, -np.inf]


@examples(0.2)
@given(cloud_setup, st.sampled_from(BAD_VALUES), st.sampled_from(["points", "queries"]), st.data())
def test_non_finite_coordinates_are_refused(setup, bad, where, data):
    p, q, r = setup
    target = p if where == "points" else q
    if len(target) == 0:
        target = np.zeros((1, 3), np.float32)
    target = target.copy()
    target[data.draw(st.integers(0, len(target) - 1)), data.draw(st.integers(0, 2))] = bad
    if data.draw(st.booleans()):
        target = target.astype(np.float64)
    if where == "points":
        calls = [
            lambda: rote.RadiusGrid(target, r),
            lambda: rote.KDTree(target),
            lambda: rote.TraversalIndex([target, q], r),
            lambda: rote.compute_ppscore(q, [q, target], r),
            lambda: ops.furthest_point_sample(torch.from_numpy(target), 1),
            lambda: ops.ball_query(torch.from_numpy(target), torch.zeros(1, 3), r, 2),
            lambda: ops.three_nn(torch.zeros(1, 3), torch.from_numpy(target)),
        ]
    else:
        grid, tree, index = rote.RadiusGrid(p, r), rote.KDTree(p), rote.TraversalIndex([p, p], r)
        calls = [
            lambda: grid.count(target),
            lambda: grid.search(target),
            lambda: tree.count_radius(target, r),
            lambda: tree.knn(target, 2),
            lambda: index.counts(target),
            lambda: index.ppscore(target),
            lambda: rote.compute_ppscore(target, [p, p], r),
        ]
        if len(p):
            calls += [
                lambda: ops.ball_query(torch.from_numpy(p), torch.from_numpy(target), r, 2),
                lambda: ops.three_nn(torch.from_numpy(target), torch.from_numpy(p)),
            ]
    for call in calls:
        with pytest.raises(ValueError, match="non-finite"):
            call()


@examples(0.2)
@given(st.sampled_from([0.0, -0.3, np.nan, np.inf, -np.inf]))
def test_bad_radius_is_refused(radius):
    p = np.zeros((3, 3), np.float32)
    with pytest.raises(ValueError, match="radius"):
        rote.RadiusGrid(p, radius)
    with pytest.raises(ValueError, match="radius"):
        rote.TraversalIndex([p, p], radius)
    if not (radius == 0.0):  # the KD-tree accepts radius 0 (it counts nothing)
        with pytest.raises(ValueError, match="radius"):
            rote.KDTree(p).count_radius(p, radius)


# ------------------------------------------------------------------ aggregation

ATOL = 2e-5  # float32 rounding of coordinates up to ~100 m (as tests/test_aggregate.py)


def _pose(yaw, pitch, t):
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    m = np.eye(4)
    m[:3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    m[:3, 3] = t
    return m


angles = st.floats(-math.pi, math.pi)
shifts = st.tuples(*[st.floats(-30, 30)] * 3)


@st.composite
def aggregate_setup(draw):
    F = draw(st.integers(1, 4))
    frames = []
    for _ in range(F):
        frames.append(draw(st.integers(0, 25).flatmap(lambda m: coords(m, st.floats(-20, 20, width=32), np.float32))))
    poses = np.stack([_pose(draw(angles), draw(st.floats(-0.2, 0.2)), draw(shifts)) for _ in range(F)])
    ref = _pose(draw(angles), 0.0, draw(shifts))
    max_range = draw(st.none() | st.floats(1.0, 60.0))
    ego_box = draw(st.none() | st.floats(0.5, 10.0) | st.tuples(st.floats(0.5, 10.0), st.floats(0.5, 10.0)))
    return frames, poses, ref, max_range, ego_box


@examples(0.3)
@given(aggregate_setup(), st.none() | st.sampled_from([0.25, 1.0, 3.0]))
def test_aggregate_traversal_matches_reference(setup, voxel):
    frames, poses, ref, max_range, ego_box = setup
    # The range crop keeps x^2 + y^2 <= max_range^2 of the transformed point,
    # whose last bits depend on how the two poses are multiplied (not part of
    # the contract): points within rounding distance of the circle, or of an
    # ego-box edge, are left out of the inputs.
    ref_all = ref_transform(frames, poses, ref)
    if max_range is not None and len(ref_all):
        hypothesis.assume((np.abs(np.hypot(ref_all[:, 0], ref_all[:, 1]) - max_range) > 1e-6).all())
    want = ref_transform(frames, poses, ref, max_range=max_range, ego_box=ego_box)
    got = rote.aggregate_traversal(frames, poses, ref, max_range=max_range, ego_box=ego_box, num_threads=1)
    assert got.dtype == np.float32 and got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)
    if voxel is not None:
        vox = rote.aggregate_traversal(
            frames, poses, ref, max_range=max_range, ego_box=ego_box, voxel_size=voxel, num_threads=1
        )
        cent, _, vid = ref_voxel(got, voxel)
        # The voxel of a point within rounding distance of a voxel face is
        # not defined by the contract either: compare only when none is.
        if len(got):
            lo = got.astype(np.float64).min(axis=0)
            frac = (got.astype(np.float64) - lo) / voxel
            hypothesis.assume((np.abs(frac - np.round(frac)) > 1e-6).all() or voxel is None)
        assert vox.shape == cent.shape
        np.testing.assert_allclose(vox, cent, rtol=0, atol=ATOL)


# ------------------------------------------------------------------ regressions found by the properties


def test_regression_points_seen_in_one_traversal_score_exactly_zero():
    """Found by test_ppscore_counts_and_scores (issue #20): a neighbourhood
    occupied in a single traversal scored ~6e-16 instead of the documented 0
    (the core's log S - (sum n log n) / S leaves a rounding residue when one
    count is S: 158 of the counts 1..2000 did, 23 and 39 the first), so
    `tau == 0` and `tau > 0` tests misjudged such points."""
    n = np.arange(1, 2001)
    for T in (2, 3, 7):
        counts = np.zeros((len(n), T), np.int64)
        counts[np.arange(len(n)), np.arange(len(n)) % T] = n
        np.testing.assert_array_equal(rote.entropy_score(counts), 0.0)
    # The same through an index: 39 copies of one point in one traversal.
    p = np.repeat(np.float32([[0.0, 0.0, 0.0]]), 39, axis=0)
    index = rote.TraversalIndex([p, np.zeros((0, 3), np.float32), np.float32([[5, 5, 5]])], 0.3)
    np.testing.assert_array_equal(index.ppscore(p[:1]), [0.0])
