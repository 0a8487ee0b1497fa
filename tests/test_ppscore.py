"""rote.TraversalIndex, rote.compute_ppscore and rote.entropy_score against a
brute-force numpy reference (docs/method.md §2).

Reference: per traversal t, N_t(q) = #{p in S_t : d2(p, q) < r*r} with d2 in
float64 from the float32-rounded coordinates (dx = float64(p_x) - float64(q_x),
d2 = dx*dx + dy*dy + dz*dz); tau = H(N / sum N) / log T (natural log), 0 where
every count is 0.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _kernels import band_count_kernel  # noqa: F401  (each test under each count kernel)
from _references import ref_counts, ref_entropy  # the brute-force reference

import rote

# ----------------------------------------------------------------- helpers


def check_index(queries, traversals, radius, **kwargs):
    """Counts exact, scores within 1e-6, for TraversalIndex and compute_ppscore."""
    want_counts = ref_counts(queries, traversals, radius)
    want_tau = ref_entropy(want_counts)
    index = rote.TraversalIndex(traversals, radius, **kwargs)
    assert index.num_traversals == len(traversals)
    counts = index.counts(queries)
    assert counts.dtype == np.int32 and counts.shape == (len(queries), len(traversals))
    np.testing.assert_array_equal(counts, want_counts)
    tau = index.ppscore(queries)
    assert tau.dtype == np.float32 and tau.shape == (len(queries),)
    np.testing.assert_allclose(tau, want_tau, rtol=0, atol=1e-6)
    assert ((tau >= 0) & (tau <= 1)).all()
    np.testing.assert_array_equal(tau[want_counts.sum(axis=1) == 0], 0.0)
    direct = rote.compute_ppscore(queries, traversals, radius)
    assert direct.dtype == np.float32 and direct.shape == (len(queries),)
    np.testing.assert_array_equal(direct, tau)
    np.testing.assert_array_equal(rote.compute_ppscore(queries, index), tau)
    return want_counts, tau


# ----------------------------------------------------------------- scenes
# Each returns (queries (N, 3) float32, list of T traversals, radius).


def _rng(seed):
    return np.random.default_rng(seed)


def scene_street(T, seed=0, n=600):
    """A persistent background in every traversal, plus a 'car' in the first one."""
    rng = _rng(seed)
    ground = lambda m: np.column_stack([rng.uniform(0, 6, m), rng.uniform(0, 3, m), rng.normal(0, 0.02, m)])  # noqa: E731
    car = lambda m: rng.uniform([2, 1, 0.2], [3.5, 2, 1.5], (m, 3))  # noqa: E731
    travs = [ground(n) for _ in range(T)]
    travs[0] = np.concatenate([travs[0], car(n // 3)])
    travs = [t.astype(np.float32) for t in travs]
    q = np.concatenate([ground(300), car(100), rng.uniform(-1, 7, (100, 3))]).astype(np.float32)
    return q, travs, 0.3


def scene_lattice_ties(offset=0.0):
    """0.125-step lattices, shifted per traversal by whole steps; r = 0.375:
    exact ties on (3, 0, 0) and (2, 2, 1) steps."""
    g = np.arange(7) * 0.125
    xyz = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    travs = [
        (xyz + offset).astype(np.float32),
        (xyz[::2] + offset + 0.125).astype(np.float32),
        (xyz[::3] + offset - 0.25).astype(np.float32),
    ]
    q = (xyz[::4] + offset).astype(np.float32)
    return q, travs, 0.375


def scene_float32_ties_03():
    """r = 0.3: points at float32(q + 0.3 u) and one ulp around, per traversal."""
    rng = _rng(3)
    q = rng.uniform(0, 2, (60, 3)).astype(np.float32)
    travs = []
    for t in range(3):
        u = rng.normal(size=(8, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        u = np.concatenate([u, np.eye(3)[[t]], -np.eye(3)[[t]]])
        on = (q.astype(np.float64)[:, None, :] + 0.3 * u[None]).reshape(-1, 3).astype(np.float32)
        step = np.float32(np.inf) if t % 2 else np.float32(-np.inf)
        travs.append(np.concatenate([on, np.nextafter(on, step)]).astype(np.float32))
    return q, travs, 0.3


def scene_duplicates():
    c = np.float32([[1, 1, 1]])
    travs = [
        np.repeat(c, 200, axis=0),
        np.repeat(c, 3, axis=0),
        np.concatenate([np.repeat(c, 50, axis=0), np.repeat(np.float32([[1.25, 1, 1]]), 50, axis=0)]),
    ]
    q = np.float32([[1, 1, 1], [1.25, 1, 1], [1.125, 1, 1], [1, 1.2, 1], [1.5, 1, 1], [0, 0, 0]])
    return q, travs, 0.25


def scene_one_cell():
    rng = _rng(5)
    travs = [rng.uniform(0, 0.2, (m, 3)).astype(np.float32) for m in (300, 150, 400, 10)]
    q = np.concatenate([travs[0][:40], rng.uniform(-0.4, 0.6, (150, 3))]).astype(np.float32)
    return q, travs, 0.3


def scene_far_clusters():
    """Two clusters 1 km apart; one traversal sees only one of them."""
    rng = _rng(6)
    a = lambda m: rng.uniform(0, 2, (m, 3))  # noqa: E731
    b = lambda m: rng.uniform(1000, 1002, (m, 3))  # noqa: E731
    travs = [np.concatenate([a(400), b(400)]), np.concatenate([a(300), b(500)]), a(500)]
    travs = [t.astype(np.float32) for t in travs]
    q = np.concatenate([a(100), b(100), [[500, 500, 500]], rng.uniform(0, 1002, (50, 3))]).astype(np.float32)
    return q, travs, 0.3


def scene_offset_1e4():
    q, travs, r = scene_street(3, seed=7)
    off = np.float32(1e4)
    return (q + off).astype(np.float32), [(t + off).astype(np.float32) for t in travs], r


def scene_single_point_traversals():
    travs = [np.float32([[0, 0, 0]]), np.float32([[0.1, 0, 0]]), np.float32([[5, 5, 5]])]
    q = np.float32([[0, 0, 0], [0.05, 0, 0], [0.3, 0, 0], [0.4, 0, 0], [5, 5, 5.2], [2.5, 2.5, 2.5]])
    return q, travs, 0.3


def scene_with_empty_traversal():
    q, travs, r = scene_street(4, seed=9)
    travs[2] = np.empty((0, 3), np.float32)
    return q, travs, r


SCENES = {
    "street_T2": lambda: scene_street(2, seed=1),
    "street_T5": lambda: scene_street(5, seed=2),
    "street_T20": lambda: scene_street(20, seed=3, n=250),
    "lattice_ties": scene_lattice_ties,
    "lattice_ties_offset_1e4": lambda: scene_lattice_ties(1e4),
    "float32_ties_0.3": scene_float32_ties_03,
    "duplicates": scene_duplicates,
    "one_cell": scene_one_cell,
    "far_clusters_1km": scene_far_clusters,
    "offset_1e4": scene_offset_1e4,
    "single_point_traversals": scene_single_point_traversals,
    "with_empty_traversal": scene_with_empty_traversal,
}


@pytest.mark.parametrize("name", sorted(SCENES))
def test_counts_and_scores_match_brute_force(name):
    q, travs, r = SCENES[name]()
    counts, tau = check_index(q, travs, r)
    # Every scene exercises something: some neighbours, and not all scores 0.
    assert counts.sum() > 0


@pytest.mark.parametrize("offset", [0.0, 1e4])
def test_lattice_scene_has_exact_ties(offset):
    q, travs, r = scene_lattice_ties(offset)
    p = travs[0].astype(np.float64)
    d2 = ((p[None] - q.astype(np.float64)[:, None]) ** 2).sum(axis=2)
    assert (d2 == r * r).sum() > 0


def test_float32_scene_has_near_ties_on_both_sides():
    q, travs, r = scene_float32_ties_03()
    p = np.concatenate(travs).astype(np.float64)
    d2 = ((p[None] - q.astype(np.float64)[:, None]) ** 2).sum(axis=2)
    close = np.abs(d2 - r * r) < 1e-6
    assert (close & (d2 < r * r)).sum() > 20
    assert (close & (d2 >= r * r)).sum() > 20


def test_street_scene_scores_separate_car_from_background():
    """Sanity of the semantics: the car (in 1 of 5 traversals) scores low, ground high."""
    q, travs, r = scene_street(5, seed=2)
    tau = rote.compute_ppscore(q, travs, r)
    assert np.median(tau[:300]) > 0.8
    assert np.median(tau[300:400]) < 0.3


def test_known_values():
    # Counts built by hand: equal everywhere -> 1; one traversal only -> 0; none -> 0.
    travs = [
        np.float32([[0, 0, 0], [10, 0, 0], [20, 0, 0]]),
        np.float32([[0, 0, 0], [20, 0, 0], [20, 0.1, 0], [20, 0, 0.1]]),
        np.float32([[0, 0, 0], [30, 0, 0]]),
    ]
    q = np.float32([[0, 0, 0], [10, 0, 0], [20, 0, 0], [40, 0, 0]])
    index = rote.TraversalIndex(travs, 0.3)
    np.testing.assert_array_equal(index.counts(q), [[1, 1, 1], [1, 0, 0], [1, 3, 0], [0, 0, 0]])
    tau = index.ppscore(q)
    h = -(0.25 * math.log(0.25) + 0.75 * math.log(0.75)) / math.log(3)
    np.testing.assert_allclose(tau, [1.0, 0.0, h, 0.0], rtol=0, atol=1e-6)


def test_all_traversals_empty():
    travs = [np.empty((0, 3), np.float32), np.empty((0, 3), np.float32)]
    q = np.float32([[0, 0, 0], [1, 2, 3]])
    index = rote.TraversalIndex(travs, 0.3)
    np.testing.assert_array_equal(index.counts(q), np.zeros((2, 2)))
    np.testing.assert_array_equal(index.ppscore(q), [0.0, 0.0])


def test_empty_queries():
    _, travs, r = scene_street(3)
    index = rote.TraversalIndex(travs, r)
    empty = np.empty((0, 3), np.float32)
    c = index.counts(empty)
    assert c.shape == (0, 3) and c.dtype == np.int32
    tau = index.ppscore(empty)
    assert tau.shape == (0,) and tau.dtype == np.float32
    tau = rote.compute_ppscore(empty, travs, r)
    assert tau.shape == (0,) and tau.dtype == np.float32


def test_queries_far_outside():
    _, travs, r = scene_street(3)
    q = np.float32([[1e6, 0, 0], [-1e6, 3, 0], [3, 1.5, 1e5], [1e30, -1e30, 1e30], [3.0e38, 0, 0], [3, 1.5, 0]])
    index = rote.TraversalIndex(travs, r)
    counts = index.counts(q)
    np.testing.assert_array_equal(counts, ref_counts(q, travs, r))
    assert counts[:-1].sum() == 0 and counts[-1].sum() > 0
    np.testing.assert_array_equal(index.ppscore(q)[:-1], 0.0)


def test_query_order_is_preserved():
    q, travs, r = scene_street(4, seed=4)
    index = rote.TraversalIndex(travs, r)
    perm = _rng(10).permutation(len(q))
    np.testing.assert_array_equal(index.counts(q[perm]), index.counts(q)[perm])
    np.testing.assert_array_equal(index.ppscore(q[perm]), index.ppscore(q)[perm])


def test_index_is_reusable_across_scans():
    _, travs, r = scene_street(3, seed=5)
    index = rote.TraversalIndex(travs, r)
    rng = _rng(11)
    for _ in range(3):
        q = rng.uniform(-1, 7, (200, 3)).astype(np.float32)
        np.testing.assert_array_equal(index.counts(q), ref_counts(q, travs, r))


def test_index_keeps_its_own_copy():
    q, travs, r = scene_street(3, seed=6)
    index = rote.TraversalIndex(travs, r)
    before = index.counts(q)
    for t in travs:
        t[:] = 1e6  # mutating the caller's arrays must not change the index
    np.testing.assert_array_equal(index.counts(q), before)


def test_properties():
    _, travs, _ = scene_street(4)
    index = rote.TraversalIndex(travs, 0.45)
    assert index.num_traversals == 4
    assert index.radius == 0.45
    assert rote.TraversalIndex(travs).radius == 0.3  # the default


def test_default_radius_is_0_3():
    q, travs, _ = scene_float32_ties_03()
    want = ref_entropy(ref_counts(q, travs, 0.3))
    np.testing.assert_allclose(rote.compute_ppscore(q, travs), want, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(rote.TraversalIndex(travs).counts(q), ref_counts(q, travs, 0.3))


def test_traversals_as_tuple():
    q, travs, r = scene_street(2, seed=8)
    np.testing.assert_array_equal(rote.compute_ppscore(q, tuple(travs), r), rote.compute_ppscore(q, travs, r))


@pytest.mark.parametrize("radius", [0.1, 0.3, 0.8])
def test_various_radii(radius):
    q, travs, _ = scene_street(3, seed=12)
    check_index(q, travs, radius)


# ----------------------------------------------------------------- input formats


@pytest.mark.parametrize("fmt", ["n_by_4", "float64", "fortran", "strided"])
def test_input_layouts(fmt):
    q, travs, r = scene_street(3, seed=13)
    want = ref_counts(q, travs, r)

    def convert(a):
        if fmt == "n_by_4":
            return np.concatenate([a, np.full((len(a), 1), 7.0, np.float32)], axis=1)
        if fmt == "float64":
            return a.astype(np.float64)
        if fmt == "fortran":
            return np.asfortranarray(a)
        padded = np.zeros((2 * len(a), 4), np.float32)
        padded[::2, :3] = a
        return padded[::2, :3]

    qc, tc = convert(q), [convert(t) for t in travs]
    index = rote.TraversalIndex(tc, r)
    np.testing.assert_array_equal(index.counts(qc), want)
    np.testing.assert_allclose(rote.compute_ppscore(qc, tc, r), ref_entropy(want), rtol=0, atol=1e-6)


def test_float64_inputs_use_float32_rounded_values():
    rng = _rng(14)
    q64 = rng.uniform(0, 2, (150, 3))
    travs64 = []
    for _ in range(2):
        u = rng.normal(size=(150, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        travs64.append(q64 + 0.3 * u)  # at exactly 0.3 in float64
    want = ref_counts(q64, travs64, 0.3)  # the reference rounds to float32
    exact64 = np.stack([(((t[None] - q64[:, None]) ** 2).sum(axis=2) < 0.09).sum(axis=1) for t in travs64], axis=1)
    assert (exact64 != want).any()  # the rounding decides here
    np.testing.assert_array_equal(rote.TraversalIndex(travs64, 0.3).counts(q64), want)


# ----------------------------------------------------------------- threads


@pytest.mark.parametrize("name", ["street_T5", "far_clusters_1km", "duplicates"])
def test_num_threads_results_identical(name):
    q, travs, r = SCENES[name]()
    want = ref_counts(q, travs, r)
    taus = []
    for nt in (1, 2, None):
        index = rote.TraversalIndex(travs, r, num_threads=nt)
        np.testing.assert_array_equal(index.counts(q, num_threads=nt), want)
        taus.append(index.ppscore(q, num_threads=nt))
        np.testing.assert_array_equal(rote.compute_ppscore(q, travs, r, num_threads=nt), taus[-1])
    np.testing.assert_array_equal(taus[0], taus[1])
    np.testing.assert_array_equal(taus[0], taus[2])


# ----------------------------------------------------------------- entropy_score


def test_entropy_score_matches_reference():
    rng = _rng(20)
    for T in (2, 3, 7, 20):
        c = rng.integers(0, 6, (400, T))
        c[:20] = 0
        c[20:40] = 5
        c[40:60, 1:] = 0
        got = rote.entropy_score(c)
        assert got.dtype == np.float32 and got.shape == (400,)
        np.testing.assert_allclose(got, ref_entropy(c), rtol=0, atol=1e-6)
        np.testing.assert_array_equal(got[:20], 0.0)
        np.testing.assert_allclose(got[20:40], 1.0, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(got[40:60], 0.0)


def test_entropy_score_equals_ppscore_of_counts():
    q, travs, r = scene_street(5, seed=21)
    index = rote.TraversalIndex(travs, r)
    np.testing.assert_allclose(rote.entropy_score(index.counts(q)), index.ppscore(q), rtol=0, atol=1e-7)


@pytest.mark.parametrize(
    "counts",
    [[[2**31, 2**31], [3 * 10**9, 10**9], [2**31 + 5, 0]], [[1.7, 1.2], [0.5, 0.5], [2.5, 0.0]]],
    ids=["beyond_int32", "fractional"],
)
def test_entropy_score_never_silently_wrong(counts):
    """Counts it cannot represent exactly must be rejected (ValueError) or scored correctly."""
    c = np.asarray(counts)
    try:
        got = rote.entropy_score(c)
    except ValueError:
        return
    np.testing.assert_allclose(got, ref_entropy(c), rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "bad",
    [np.zeros((3, 1), int), np.zeros(4, int), np.zeros((2, 2, 2), int), np.array([[1, -1]])],
    ids=["T1", "1d", "3d", "negative"],
)
def test_entropy_score_bad_counts(bad):
    with pytest.raises(ValueError, match="counts"):
        rote.entropy_score(bad)


# ----------------------------------------------------------------- errors


def _ok():
    return scene_street(2, seed=30)


@pytest.mark.parametrize("travs", [[], [np.zeros((5, 3), np.float32)]], ids=["T0", "T1"])
def test_fewer_than_two_traversals(travs):
    q, _, _ = _ok()
    with pytest.raises(ValueError, match="at least 2 traversals"):
        rote.TraversalIndex(travs, 0.3)
    with pytest.raises(ValueError, match="at least 2 traversals"):
        rote.compute_ppscore(q, travs, 0.3)


@pytest.mark.parametrize(
    "travs", [np.zeros((3, 10, 3), np.float32), np.zeros((10, 3), np.float32)], ids=["3d_array", "2d_array"]
)
def test_traversals_as_single_ndarray(travs):
    q, _, _ = _ok()
    with pytest.raises(ValueError, match="sequence"):
        rote.TraversalIndex(travs, 0.3)
    with pytest.raises(ValueError, match="sequence"):
        rote.compute_ppscore(q, travs, 0.3)


def test_traversals_not_a_sequence():
    q, travs, _ = _ok()
    with pytest.raises(ValueError, match="sequence"):
        rote.compute_ppscore(q, (t for t in travs), 0.3)


BAD = [
    (np.zeros((5, 2), np.float32), "shape"),
    (np.zeros(6, np.float32), "shape"),
    (np.zeros((5, 3, 1), np.float32), "shape"),
    (np.array([["a", "b", "c"]]), "real numbers"),
    (np.array([[1.0, 2.0, 3.0]], dtype=object), "real numbers"),
    (np.float32([[0, 0, 0], [np.nan, 0, 0]]), "non-finite"),
    (np.float32([[0, 0, 0], [0, 0, np.inf]]), "non-finite"),
    (np.float64([[0, -np.inf, 0]]), "non-finite"),
]
BAD_IDS = ["n_by_2", "1d", "3d", "strings", "object", "nan", "inf", "minus_inf_f64"]


@pytest.mark.parametrize("bad,phrase", BAD, ids=BAD_IDS)
def test_bad_traversal(bad, phrase):
    q, travs, _ = _ok()
    for pos in (0, 1):
        bad_travs = list(travs)
        bad_travs[pos] = bad
        with pytest.raises(ValueError, match=phrase) as info:
            rote.TraversalIndex(bad_travs, 0.3)
        assert f"traversals[{pos}]" in str(info.value)  # names which traversal
        with pytest.raises(ValueError, match=phrase):
            rote.compute_ppscore(q, bad_travs, 0.3)


@pytest.mark.parametrize("bad,phrase", BAD, ids=BAD_IDS)
def test_bad_points(bad, phrase):
    _, travs, _ = _ok()
    index = rote.TraversalIndex(travs, 0.3)
    with pytest.raises(ValueError, match=phrase):
        index.counts(bad)
    with pytest.raises(ValueError, match=phrase):
        index.ppscore(bad)
    with pytest.raises(ValueError, match=phrase):
        rote.compute_ppscore(bad, travs, 0.3)
    with pytest.raises(ValueError, match=phrase):
        rote.compute_ppscore(bad, index)


@pytest.mark.parametrize("radius", [0.0, -0.3, float("nan"), float("inf"), "abc", None])
def test_bad_radius(radius):
    q, travs, _ = _ok()
    with pytest.raises(ValueError, match="radius"):
        rote.TraversalIndex(travs, radius)
    with pytest.raises(ValueError, match="radius"):
        rote.compute_ppscore(q, travs, radius)


@pytest.mark.parametrize("nt", [0, -1, 1.5, True])
def test_bad_num_threads(nt):
    q, travs, _ = _ok()
    with pytest.raises(ValueError, match="num_threads"):
        rote.TraversalIndex(travs, 0.3, num_threads=nt)
    with pytest.raises(ValueError, match="num_threads"):
        rote.compute_ppscore(q, travs, 0.3, num_threads=nt)
    index = rote.TraversalIndex(travs, 0.3)
    with pytest.raises(ValueError, match="num_threads"):
        index.counts(q, num_threads=nt)
    with pytest.raises(ValueError, match="num_threads"):
        index.ppscore(q, num_threads=nt)
    with pytest.raises(ValueError, match="num_threads"):
        rote.compute_ppscore(q, index, num_threads=nt)


# ----------------------------------------------------------------- larger traversals


def test_large_traversals_all_thread_counts():
    """Traversals big enough for the index to build in parallel."""
    rng = _rng(40)

    def street(n, cars):
        g = np.column_stack([rng.uniform(0, 50, n), rng.uniform(-6, 6, n), rng.normal(0, 0.03, n)])
        if cars:
            g = np.concatenate([g, rng.uniform([10, 2, 0.2], [14, 4, 1.6], (3000, 3))])
        return g.astype(np.float32)

    travs = [street(60_000, cars=(t == 1)) for t in range(3)]
    q = np.concatenate([street(300, cars=False), rng.uniform([10, 2, 0.2], [14, 4, 1.6], (100, 3))]).astype(np.float32)
    want = ref_counts(q, travs, 0.3)
    assert want.max() > 3 and (want[:, 1] > want[:, 0]).any()  # dense, and the cars show up
    want_tau = ref_entropy(want)
    for nt in (1, 2, None):
        index = rote.TraversalIndex(travs, 0.3, num_threads=nt)
        np.testing.assert_array_equal(index.counts(q, num_threads=nt), want)
        np.testing.assert_allclose(index.ppscore(q, num_threads=nt), want_tau, rtol=0, atol=1e-6)


@pytest.mark.parametrize("wanted", [[0], [2, 1], [1, 1, 3], [], [0, 1, 2, 3]])
def test_counts_of_some_traversals_only(wanted):
    q, travs, r = scene_street(4, seed=5)
    full = ref_counts(q, travs, r)
    got = rote.TraversalIndex(travs, r).counts(q, traversals=wanted)
    keep = np.zeros(len(travs), bool)
    keep[wanted] = True
    np.testing.assert_array_equal(got[:, keep], full[:, keep])
    assert (got[:, ~keep] == 0).all()


@pytest.mark.parametrize("bad", [[4], [-1], [[0, 1]], [0.5]])
def test_counts_refuse_traversals_the_index_lacks(bad):
    q, travs, r = scene_street(4, seed=5)
    with pytest.raises(ValueError, match="traversal"):
        rote.TraversalIndex(travs, r).counts(q, traversals=bad)


def test_unknown_count_kernel_is_refused():
    from rote import _core

    with pytest.raises(ValueError, match="unknown count kernel"):
        _core.set_band_count_kernel("avx512")
