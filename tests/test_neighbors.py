"""rote.RadiusGrid and rote.KDTree against a brute-force numpy reference.

The reference is the documented semantics: the coordinates are rounded to
float32 first, then every distance is computed in float64 as
dx = float64(p_x) - float64(q_x) (same for y, z), d2 = dx*dx + dy*dy + dz*dz
(in that order), and a point counts iff d2 < r*r (strict).
"""

from __future__ import annotations

import numpy as np
import pytest
from _kernels import band_count_kernel  # noqa: F401  (each test under each count kernel)
from _references import ref_knn, ref_lists, ref_sq_dists, ref_within  # the brute-force reference

import rote

# ----------------------------------------------------------------- helpers


def assert_lists_equal(got, want):
    assert isinstance(got, list)
    assert len(got) == len(want)
    for i, (g, w) in enumerate(zip(got, want)):
        assert g.dtype == np.int64, f"query {i}: dtype {g.dtype}"
        np.testing.assert_array_equal(g, w, err_msg=f"query {i}")


# ----------------------------------------------------------------- clouds
# Each builder returns (points float32 (N, 3), queries float32 (Q, 3), radius).


def _rng(seed):
    return np.random.default_rng(seed)


def cloud_random():
    rng = _rng(1)
    p = rng.uniform(0.0, 3.0, (2000, 3)).astype(np.float32)
    q = np.concatenate([p[:200], rng.uniform(-0.5, 3.5, (300, 3))]).astype(np.float32)
    return p, q, 0.3


def _lattice(offset, n=8, step=0.125):
    g = np.arange(n) * step
    xyz = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    return (xyz + offset).astype(np.float32)


def cloud_lattice_axis_ties():
    # 0.125-step lattice, r = 0.5 = 4 steps: neighbours at exactly r along the axes.
    p = _lattice(0.0)
    q = np.concatenate([p[::3], p[::7] + np.float32(0.0625)]).astype(np.float32)
    return p, q, 0.5


def cloud_lattice_diagonal_ties_offset():
    # r = 0.375 = 3 steps: exact ties along the axes and on (2, 2, 1) steps
    # (4 + 4 + 1 = 9), at an offset of 1e4 m (0.125 is a multiple of the
    # float32 spacing there, so the lattice is exact).
    p = _lattice(1e4)
    q = p[::5].copy()
    return p, q, 0.375


def cloud_lattice_pythagorean_ties():
    # r = 0.625 = 5 steps: ties on (5, 0, 0) and (3, 4, 0) steps.
    p = _lattice(-2.0, n=10)
    q = p[::9].copy()
    return p, q, 0.625


def cloud_quarter_ties():
    # Points at exactly 0.25 from the queries along each axis, plus random fill.
    rng = _rng(2)
    q = (np.round(rng.uniform(0, 2, (60, 3)) * 64) / 64).astype(np.float32)  # exact in float32
    offs = np.array([[0.25, 0, 0], [-0.25, 0, 0], [0, 0.25, 0], [0, -0.25, 0], [0, 0, 0.25], [0, 0, -0.25]])
    p = np.concatenate([(q[:, None, :] + offs[None]).reshape(-1, 3), rng.uniform(0, 2, (500, 3))]).astype(np.float32)
    return p, q, 0.25


def cloud_float32_ties_03():
    # r = 0.3: points at float32(q + 0.3 * u) for unit directions u, and their
    # float32 neighbours one ulp away: the rounding puts them just inside or
    # just outside; the reference decides.
    rng = _rng(3)
    q = rng.uniform(0, 2, (80, 3)).astype(np.float32)
    dirs = np.concatenate([np.eye(3), -np.eye(3), rng.normal(size=(6, 3))])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    on = (q.astype(np.float64)[:, None, :] + 0.3 * dirs[None]).reshape(-1, 3).astype(np.float32)
    up = np.nextafter(on, np.float32(np.inf))
    down = np.nextafter(on, np.float32(-np.inf))
    p = np.concatenate([on, up, down]).astype(np.float32)
    return p, q, 0.3


def cloud_duplicates():
    rng = _rng(4)
    c = np.array([1.0, 1.0, 1.0], dtype=np.float32)
    p = np.concatenate(
        [
            np.repeat(c[None], 300, axis=0),
            rng.uniform(0.5, 1.5, (100, 3)),
            np.repeat(np.float32([[1.25, 1.0, 1.0]]), 50, axis=0),
        ]
    ).astype(np.float32)
    q = np.float32([[1, 1, 1], [1.25, 1, 1], [1.5, 1, 1], [1, 1, 1.2], [0.75, 1, 1], [1.125, 1, 1]])
    q = np.concatenate([q, p[::7]]).astype(np.float32)
    return p, q, 0.25


def cloud_one_cell():
    rng = _rng(5)
    p = rng.uniform(0.0, 0.2, (600, 3)).astype(np.float32)
    q = np.concatenate([p[:50], rng.uniform(-0.4, 0.6, (200, 3))]).astype(np.float32)
    return p, q, 0.3


def cloud_far_clusters():
    rng = _rng(6)
    a = rng.uniform(0, 2, (800, 3))
    b = rng.uniform(1000, 1002, (800, 3))
    p = np.concatenate([a, b]).astype(np.float32)
    q = np.concatenate([a[:100], b[:100], rng.uniform(0, 1002, (100, 3)), [[500, 500, 500], [1001, 1001, 1001]]])
    return p, q.astype(np.float32), 0.3


def cloud_offset_1e4():
    rng = _rng(7)
    p = (1e4 + rng.uniform(0, 3, (2000, 3))).astype(np.float32)
    q = np.concatenate([p[:150], (1e4 + rng.uniform(-0.5, 3.5, (250, 3))).astype(np.float32)])
    return p, q, 0.3


def cloud_sparse_empty_cells():
    # A few points scattered over a large box: most cells are empty.
    rng = _rng(8)
    p = rng.uniform(-50, 50, (300, 3)).astype(np.float32)
    q = np.concatenate([p[:100] + rng.normal(scale=0.2, size=(100, 3)), rng.uniform(-60, 60, (100, 3))])
    return p, q.astype(np.float32), 0.7


def cloud_bbox_faces():
    # Queries just inside / at / just outside r beyond each face of the cloud's
    # bounding box (where the index's lattice ends).
    rng = _rng(9)
    p = rng.uniform(0, 2, (500, 3)).astype(np.float32)
    r = 0.25
    ext = np.concatenate([p.argmin(axis=0), p.argmax(axis=0)])
    qs = []
    for k, i in enumerate(ext):
        axis, sign = k % 3, (-1.0 if k < 3 else 1.0)
        for d in (0.0, 0.1, r * (1 - 1e-6), r, r * (1 + 1e-6), 0.3, 2 * r, 2 * r * (1 + 1e-6)):
            q = p[i].astype(np.float64)
            q[axis] += sign * d
            qs.append(q)
    return p, np.asarray(qs, np.float32), r


def cloud_single_point():
    p = np.float32([[0.5, -0.25, 2.0]])
    q = np.float32([[0.5, -0.25, 2.0], [0.75, -0.25, 2.0], [0.5, -0.25, 1.8], [0.5, 0.0, 2.0], [9, 9, 9]])
    return p, q, 0.25


CLOUDS = {
    "random": cloud_random,
    "lattice_axis_ties": cloud_lattice_axis_ties,
    "lattice_diagonal_ties_offset_1e4": cloud_lattice_diagonal_ties_offset,
    "lattice_pythagorean_ties": cloud_lattice_pythagorean_ties,
    "quarter_ties": cloud_quarter_ties,
    "float32_ties_0.3": cloud_float32_ties_03,
    "duplicates": cloud_duplicates,
    "one_cell": cloud_one_cell,
    "far_clusters_1km": cloud_far_clusters,
    "offset_1e4": cloud_offset_1e4,
    "sparse_empty_cells": cloud_sparse_empty_cells,
    "single_point": cloud_single_point,
    "bbox_faces": cloud_bbox_faces,
}

TIE_CLOUDS = [
    "lattice_axis_ties",
    "lattice_diagonal_ties_offset_1e4",
    "lattice_pythagorean_ties",
    "quarter_ties",
    "duplicates",
    "single_point",
]


@pytest.fixture(params=sorted(CLOUDS), scope="module")
def cloud(request):
    p, q, r = CLOUDS[request.param]()
    return request.param, p, q, r


@pytest.mark.parametrize("name", TIE_CLOUDS)
def test_tie_clouds_really_have_exact_ties(name):
    """The adversarial clouds do put points at exactly r (else the tie tests test nothing)."""
    p, q, r = CLOUDS[name]()
    d2 = ref_sq_dists(p, q)
    assert (d2 == r * r).sum() > 0


def test_float32_ties_land_on_both_sides():
    p, q, r = cloud_float32_ties_03()
    d2 = ref_sq_dists(p, q)
    close = np.abs(d2 - r * r) < 1e-6
    assert (close & (d2 < r * r)).sum() > 20
    assert (close & (d2 >= r * r)).sum() > 20


# ----------------------------------------------------------------- RadiusGrid


def test_radius_grid_count_matches_brute_force(cloud):
    name, p, q, r = cloud
    grid = rote.RadiusGrid(p, r)
    got = grid.count(q)
    assert got.dtype == np.int32
    assert got.shape == (len(q),)
    np.testing.assert_array_equal(got, ref_within(p, q, r).sum(axis=1), err_msg=name)


def test_radius_grid_search_matches_brute_force(cloud):
    name, p, q, r = cloud
    grid = rote.RadiusGrid(p, r)
    assert_lists_equal(grid.search(q), ref_lists(ref_within(p, q, r)))


def test_radius_grid_search_flat_is_csr(cloud):
    name, p, q, r = cloud
    want = ref_lists(ref_within(p, q, r))
    offsets, indices = rote.RadiusGrid(p, r).search(q, flat=True)
    assert offsets.dtype == np.int64 and indices.dtype == np.int64
    np.testing.assert_array_equal(offsets, np.concatenate([[0], np.cumsum([len(w) for w in want])]))
    np.testing.assert_array_equal(indices, np.concatenate(want).astype(np.int64))


def test_radius_grid_counts_only_index(cloud):
    name, p, q, r = cloud
    grid = rote.RadiusGrid(p, r, keep_indices=False)
    np.testing.assert_array_equal(grid.count(q), ref_within(p, q, r).sum(axis=1))
    with pytest.raises(ValueError, match="keep_indices"):
        grid.search(q)


def test_radius_grid_queries_are_the_points_themselves():
    p, _, r = cloud_random()
    got = rote.RadiusGrid(p, r).count(p)
    np.testing.assert_array_equal(got, ref_within(p, p, r).sum(axis=1))
    assert (got >= 1).all()  # every point is its own neighbour (distance 0 < r)


def test_radius_grid_properties():
    p, _, _ = cloud_random()
    grid = rote.RadiusGrid(p, 0.3)
    assert len(grid) == len(p)
    assert grid.radius == 0.3


@pytest.mark.parametrize("radius", [0.05, 0.3, 1.0, 2.5])
def test_radius_grid_various_radii(radius):
    rng = _rng(11)
    p = rng.uniform(-1, 1, (1500, 3)).astype(np.float32)
    q = rng.uniform(-1.5, 1.5, (300, 3)).astype(np.float32)
    np.testing.assert_array_equal(rote.RadiusGrid(p, radius).count(q), ref_within(p, q, radius).sum(axis=1))


def test_radius_grid_query_order_is_preserved():
    """Results come back in the caller's order, whatever the spatial order of the queries."""
    p, q, r = cloud_random()
    grid = rote.RadiusGrid(p, r)
    perm = _rng(12).permutation(len(q))
    base = grid.count(q)
    np.testing.assert_array_equal(grid.count(q[perm]), base[perm])
    lists = grid.search(q)
    assert_lists_equal(grid.search(q[perm]), [lists[i] for i in perm])


def test_radius_grid_empty_queries():
    p, _, r = cloud_random()
    grid = rote.RadiusGrid(p, r)
    empty = np.empty((0, 3), dtype=np.float32)
    c = grid.count(empty)
    assert c.shape == (0,) and c.dtype == np.int32
    assert grid.search(empty) == []
    offsets, indices = grid.search(empty, flat=True)
    np.testing.assert_array_equal(offsets, [0])
    assert indices.shape == (0,) and indices.dtype == np.int64


def test_radius_grid_empty_cloud():
    grid = rote.RadiusGrid(np.empty((0, 3), np.float32), 0.3)
    assert len(grid) == 0
    q = np.float32([[0, 0, 0], [1, 2, 3]])
    np.testing.assert_array_equal(grid.count(q), [0, 0])
    lists = grid.search(q)
    assert len(lists) == 2 and all(len(x) == 0 for x in lists)


def test_radius_grid_queries_far_outside():
    p, _, r = cloud_random()
    q = np.float32(
        [
            [1e6, 0, 0],
            [-1e6, -1e6, -1e6],
            [1.5, 1.5, 1e5],
            [1e30, 1e30, 1e30],
            [-1e30, 0, 0],
            [3.0e38, -3.0e38, 3.0e38],
            [-50, -50, -50],
            [1.5, 1.5, 1.5],
        ]
    )
    grid = rote.RadiusGrid(p, r)
    want = ref_within(p, q, r).sum(axis=1)
    assert want[:-1].sum() == 0 and want[-1] > 0
    np.testing.assert_array_equal(grid.count(q), want)
    assert_lists_equal(grid.search(q), ref_lists(ref_within(p, q, r)))


# ----------------------------------------------------------------- input formats


def _formats(p):
    """The same float32 cloud in several layouts/dtypes that must give identical results."""
    rng = _rng(13)
    extra = rng.normal(size=(len(p), 1)).astype(np.float32)
    wide = np.concatenate([p, extra], axis=1)
    padded = np.zeros((len(p) * 2, 5), np.float32)
    padded[::2, 1:4] = p
    return {
        "n_by_4": wide,
        "float64": p.astype(np.float64),
        "fortran": np.asfortranarray(p),
        "strided_slice": padded[::2, 1:4],
    }


@pytest.mark.parametrize("fmt", ["n_by_4", "float64", "fortran", "strided_slice"])
def test_input_layouts_points_and_queries(fmt):
    p, q, r = cloud_random()
    want = ref_within(p, q, r).sum(axis=1)
    pf, qf = _formats(p)[fmt], _formats(q)[fmt]
    if fmt != "float64":
        assert not (pf.flags.c_contiguous and pf.shape[1] == 3)  # really a different layout
    np.testing.assert_array_equal(rote.RadiusGrid(pf, r).count(qf), want)
    np.testing.assert_array_equal(rote.KDTree(pf).count_radius(qf, r), want)
    assert_lists_equal(rote.RadiusGrid(pf, r).search(qf), ref_lists(ref_within(p, q, r)))


def test_extra_columns_are_ignored_even_when_huge():
    p, q, r = cloud_random()
    wide = np.concatenate([p, np.full((len(p), 2), 1e9, np.float32)], axis=1)
    np.testing.assert_array_equal(rote.RadiusGrid(wide, r).count(q), ref_within(p, q, r).sum(axis=1))


def test_float64_inputs_are_rounded_to_float32_first():
    """float64 points at exactly 0.3 (in float64) from the queries: the result
    must follow the float32-rounded coordinates, not the float64 ones."""
    rng = _rng(14)
    q64 = rng.uniform(0, 2, (200, 3))
    u = rng.normal(size=(200, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    p64 = np.concatenate([q64 + 0.3 * u, q64 + 0.3 * np.eye(3)[np.arange(200) % 3]])
    want = ref_within(p64, q64, 0.3).sum(axis=1)  # the reference rounds to float32
    # The float32 rounding matters here: the float64 answer is different.
    d2_64 = ((p64[None, :, :] - q64[:, None, :]) ** 2).sum(axis=2)
    assert ((d2_64 < 0.09).sum(axis=1) != want).any()
    np.testing.assert_array_equal(rote.RadiusGrid(p64, 0.3).count(q64), want)
    np.testing.assert_array_equal(rote.KDTree(p64).count_radius(q64, 0.3), want)


def test_integer_and_list_inputs_are_accepted():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]], dtype=np.int64)
    q = [[0, 0, 0], [1, 1, 0]]
    want = ref_within(p, np.asarray(q), 1.5).sum(axis=1)
    np.testing.assert_array_equal(rote.RadiusGrid(p, 1.5).count(q), want)
    np.testing.assert_array_equal(rote.KDTree(p.tolist()).count_radius(q, 1.5), want)


# ----------------------------------------------------------------- KDTree


def test_kdtree_count_radius_scalar(cloud):
    name, p, q, r = cloud
    tree = rote.KDTree(p)
    got = tree.count_radius(q, r)
    assert got.dtype == np.int32 and got.shape == (len(q),)
    np.testing.assert_array_equal(got, ref_within(p, q, r).sum(axis=1), err_msg=name)


def test_kdtree_search_radius_scalar(cloud):
    name, p, q, r = cloud
    tree = rote.KDTree(p)
    assert_lists_equal(tree.search_radius(q, r), ref_lists(ref_within(p, q, r)))
    offsets, indices = tree.search_radius(q, r, flat=True)
    want = ref_lists(ref_within(p, q, r))
    np.testing.assert_array_equal(offsets, np.concatenate([[0], np.cumsum([len(w) for w in want])]))
    np.testing.assert_array_equal(indices, np.concatenate(want))


def test_kdtree_per_query_radii(cloud):
    name, p, q, r = cloud
    rng = _rng(15)
    # Per-query radii: random, zero, and the tie radius of the cloud.
    radii = rng.uniform(0.0, 2.5 * r, len(q))
    radii[::5] = r
    radii[1::7] = 0.0
    tree = rote.KDTree(p)
    want = ref_within(p, q, radii)
    np.testing.assert_array_equal(tree.count_radius(q, radii), want.sum(axis=1), err_msg=name)
    assert_lists_equal(tree.search_radius(q, radii), ref_lists(want))


@pytest.mark.parametrize("leaf_size", [1, 2, 16, 100])
def test_kdtree_leaf_sizes(leaf_size):
    p, q, r = cloud_duplicates()
    rp, rq, rr = cloud_random()
    for pts, qs, rad in ((p, q, r), (rp, rq, rr)):
        tree = rote.KDTree(pts, leaf_size=leaf_size)
        np.testing.assert_array_equal(tree.count_radius(qs, rad), ref_within(pts, qs, rad).sum(axis=1))
        idx, dist = tree.knn(qs, 4)
        want_idx, want_dist = ref_knn(pts, qs, 4)
        np.testing.assert_array_equal(idx, want_idx)
        np.testing.assert_array_equal(dist, want_dist)


def test_kdtree_radius_zero_counts_nothing():
    p, q, _ = cloud_random()
    np.testing.assert_array_equal(rote.KDTree(p).count_radius(q, 0.0), np.zeros(len(q)))


@pytest.mark.parametrize("k", [1, 3, 8])
def test_kdtree_knn_matches_brute_force(cloud, k):
    name, p, q, r = cloud
    idx, dist = rote.KDTree(p).knn(q, k)
    assert idx.dtype == np.int64 and dist.dtype == np.float64
    assert idx.shape == (len(q), k) and dist.shape == (len(q), k)
    want_idx, want_dist = ref_knn(p, q, k)
    np.testing.assert_array_equal(idx, want_idx, err_msg=name)
    np.testing.assert_array_equal(dist, want_dist, err_msg=name)


def test_kdtree_knn_fewer_points_than_k():
    p = np.float32([[0, 0, 0], [1, 0, 0], [0, 0, 2]])
    q = np.float32([[0.1, 0, 0], [5, 5, 5]])
    idx, dist = rote.KDTree(p).knn(q, 5)
    np.testing.assert_array_equal(idx[0], [0, 1, 2, -1, -1])
    assert np.isinf(dist[:, 3:]).all()
    want_idx, want_dist = ref_knn(p, q, 5)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_array_equal(dist, want_dist)


def test_kdtree_knn_duplicates_break_ties_by_index():
    p = np.repeat(np.float32([[1, 2, 3]]), 40, axis=0)
    p[::2] += np.float32(0.5)
    idx, dist = rote.KDTree(p, leaf_size=3).knn(np.float32([[1, 2, 3]]), 10)
    np.testing.assert_array_equal(idx[0], np.arange(1, 20, 2))
    np.testing.assert_array_equal(dist[0], np.zeros(10))


def test_kdtree_empty_tree_and_empty_queries():
    tree = rote.KDTree(np.empty((0, 3), np.float32))
    assert len(tree) == 0
    q = np.float32([[0, 0, 0]])
    np.testing.assert_array_equal(tree.count_radius(q, 1.0), [0])
    assert len(tree.search_radius(q, 1.0)[0]) == 0
    idx, dist = tree.knn(q, 2)
    np.testing.assert_array_equal(idx, [[-1, -1]])
    assert np.isinf(dist).all()

    p, _, _ = cloud_random()
    tree = rote.KDTree(p)
    assert len(tree) == len(p)
    empty = np.empty((0, 3), np.float32)
    c = tree.count_radius(empty, 0.3)
    assert c.shape == (0,) and c.dtype == np.int32
    assert tree.search_radius(empty, 0.3) == []
    idx, dist = tree.knn(empty, 3)
    assert idx.shape == (0, 3) and dist.shape == (0, 3)
    assert idx.dtype == np.int64 and dist.dtype == np.float64
    c = tree.count_radius(empty, np.empty(0))
    assert c.shape == (0,)


def test_kdtree_queries_far_outside():
    p, _, _ = cloud_random()
    q = np.float32([[1e6, 0, 0], [-1e30, 1e30, 0], [1.5, 1.5, 1.5]])
    tree = rote.KDTree(p)
    np.testing.assert_array_equal(tree.count_radius(q, 0.3), ref_within(p, q, 0.3).sum(axis=1))
    idx, dist = tree.knn(q, 2)
    want_idx, want_dist = ref_knn(p, q, 2)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_array_equal(dist, want_dist)


# ----------------------------------------------------------------- threads


@pytest.mark.parametrize("name", ["random", "duplicates", "far_clusters_1km"])
def test_num_threads_results_identical(name):
    p, q, r = CLOUDS[name]()
    results = []
    for nt in (1, 2, None):
        grid = rote.RadiusGrid(p, r, num_threads=nt)
        tree = rote.KDTree(p, num_threads=nt)
        results.append(
            (
                grid.count(q, num_threads=nt),
                grid.search(q, num_threads=nt, flat=True),
                tree.count_radius(q, r, num_threads=nt),
                tree.search_radius(q, r, num_threads=nt, flat=True),
                tree.knn(q, 3, num_threads=nt),
            )
        )
    want_count = ref_within(p, q, r).sum(axis=1)
    for res in results:
        np.testing.assert_array_equal(res[0], want_count)
        for a, b in zip(res[1:], results[0][1:]):
            np.testing.assert_array_equal(a[0], b[0])
            np.testing.assert_array_equal(a[1], b[1])


# ----------------------------------------------------------------- errors

BAD_CLOUDS = [
    (np.zeros((5, 2), np.float32), "shape"),
    (np.zeros(6, np.float32), "shape"),
    (np.zeros((5, 3, 1), np.float32), "shape"),
    (np.array([["a", "b", "c"]]), "real numbers"),
    (np.array([[1.0, 2.0, 3.0]], dtype=object), "real numbers"),
    (np.array([[1 + 1j, 0, 0]]), "real numbers"),
    ([[1.0, 2.0, 3.0], [1.0, 2.0]], "converted"),
    (np.float32([[0, 0, 0], [np.nan, 0, 0]]), "non-finite"),
    (np.float32([[0, 0, 0], [0, np.inf, 0]]), "non-finite"),
    (np.float64([[0, 0, -np.inf]]), "non-finite"),
    (np.float64([[0, 0, 1e39]]), "float32 range"),
]
BAD_IDS = [
    "n_by_2",
    "1d",
    "3d",
    "strings",
    "object",
    "complex",
    "ragged",
    "nan",
    "inf",
    "minus_inf_f64",
    "beyond_float32",
]


@pytest.mark.parametrize("bad,phrase", BAD_CLOUDS, ids=BAD_IDS)
def test_bad_points_raise(bad, phrase):
    with pytest.raises(ValueError, match=phrase):
        rote.RadiusGrid(bad, 0.3)
    with pytest.raises(ValueError, match=phrase):
        rote.KDTree(bad)


@pytest.mark.parametrize("bad,phrase", BAD_CLOUDS, ids=BAD_IDS)
def test_bad_queries_raise(bad, phrase):
    p, _, _ = cloud_random()
    grid, tree = rote.RadiusGrid(p, 0.3), rote.KDTree(p)
    for call in (
        grid.count,
        grid.search,
        lambda x: tree.count_radius(x, 0.3),
        lambda x: tree.search_radius(x, 0.3),
        lambda x: tree.knn(x, 2),
    ):
        with pytest.raises(ValueError, match=phrase):
            call(bad)


def test_nan_in_extra_column_is_not_an_error():
    p, q, r = cloud_random()
    wide = np.concatenate([p, np.full((len(p), 1), np.nan, np.float32)], axis=1)
    np.testing.assert_array_equal(rote.RadiusGrid(wide, r).count(q), ref_within(p, q, r).sum(axis=1))


@pytest.mark.parametrize("radius", [0.0, -0.3, float("nan"), float("inf"), -float("inf")])
def test_radius_grid_bad_radius(radius):
    p, _, _ = cloud_random()
    with pytest.raises(ValueError, match="radius"):
        rote.RadiusGrid(p, radius)


@pytest.mark.parametrize("radius", ["abc", None, [0.3, 0.4]])
def test_radius_grid_radius_not_a_number(radius):
    p, _, _ = cloud_random()
    with pytest.raises(ValueError, match="radius"):
        rote.RadiusGrid(p, radius)


@pytest.mark.parametrize("radius", [-0.1, float("nan"), float("inf")])
def test_kdtree_bad_radius(radius):
    p, q, _ = cloud_random()
    tree = rote.KDTree(p)
    with pytest.raises(ValueError, match="radius"):
        tree.count_radius(q, radius)
    with pytest.raises(ValueError, match="radius"):
        tree.search_radius(q, radius)
    radii = np.full(len(q), 0.3)
    radii[7] = radius
    with pytest.raises(ValueError, match="radius"):
        tree.count_radius(q, radii)


def test_kdtree_radius_array_of_wrong_length():
    p, q, _ = cloud_random()
    tree = rote.KDTree(p)
    with pytest.raises(ValueError, match="radius"):
        tree.count_radius(q, np.full(len(q) - 1, 0.3))
    with pytest.raises(ValueError, match="radius"):
        tree.search_radius(q, np.full((len(q), 1), 0.3))


@pytest.mark.parametrize("k", [0, -1, 1.5, True, "3"])
def test_kdtree_bad_k(k):
    p, q, _ = cloud_random()
    with pytest.raises(ValueError, match="k must be"):
        rote.KDTree(p).knn(q, k)


@pytest.mark.parametrize("leaf_size", [0, -4])
def test_kdtree_bad_leaf_size(leaf_size):
    with pytest.raises(ValueError, match="leaf_size"):
        rote.KDTree(np.zeros((4, 3), np.float32), leaf_size=leaf_size)


@pytest.mark.parametrize("nt", [0, -1, 1.5, True, "2"])
def test_bad_num_threads(nt):
    p, q, _ = cloud_random()
    with pytest.raises(ValueError, match="num_threads"):
        rote.RadiusGrid(p, 0.3, num_threads=nt)
    with pytest.raises(ValueError, match="num_threads"):
        rote.KDTree(p, num_threads=nt)
    grid, tree = rote.RadiusGrid(p, 0.3), rote.KDTree(p)
    for call in (
        lambda: grid.count(q, num_threads=nt),
        lambda: grid.search(q, num_threads=nt),
        lambda: tree.count_radius(q, 0.3, num_threads=nt),
        lambda: tree.knn(q, 1, num_threads=nt),
        lambda: tree.search_radius(q, 0.3, num_threads=nt),
    ):
        with pytest.raises(ValueError, match="num_threads"):
            call()


# ----------------------------------------------------------------- larger clouds


def _large_cloud(seed, n=150_000):
    """A street-like cloud big enough for the index to build in parallel."""
    rng = _rng(seed)
    ground = np.column_stack([rng.uniform(0, 60, n // 2), rng.uniform(-8, 8, n // 2), rng.normal(0, 0.03, n // 2)])
    wall = np.column_stack([rng.uniform(0, 60, n // 4), rng.normal(8, 0.02, n // 4), rng.uniform(0, 6, n // 4)])
    clutter = rng.uniform([0, -8, 0], [60, 8, 3], (n - n // 2 - n // 4, 3))
    p = np.concatenate([ground, wall, clutter]).astype(np.float32)
    q = np.concatenate([p[rng.integers(0, n, 250)], rng.uniform([-1, -9, -1], [61, 9, 7], (150, 3))]).astype(np.float32)
    return p, q


def test_large_cloud_all_thread_counts():
    p, q = _large_cloud(21)
    r = 0.3
    mask = ref_within(p, q, r)
    want_counts, want_lists = mask.sum(axis=1), ref_lists(mask)
    assert want_counts.max() > 5  # dense enough to matter
    for nt in (1, 2, None):
        grid = rote.RadiusGrid(p, r, num_threads=nt)
        assert len(grid) == len(p)
        np.testing.assert_array_equal(grid.count(q, num_threads=nt), want_counts)
        assert_lists_equal(grid.search(q, num_threads=nt), want_lists)
        tree = rote.KDTree(p, num_threads=nt)
        np.testing.assert_array_equal(tree.count_radius(q, r, num_threads=nt), want_counts)
    idx, dist = rote.KDTree(p).knn(q[:60], 6)
    want_idx, want_dist = ref_knn(p, q[:60], 6)
    np.testing.assert_array_equal(idx, want_idx)
    np.testing.assert_array_equal(dist, want_dist)
