"""Property-based tests (hypothesis) of voxelization and of the sparse-conv
rule books (built in the C++ core) against their references: the
one-point-at-a-time voxelizer of tests/_references.py, and dense torch
convolutions (values and gradients, float64) through the checks of
tests/test_sparse.py.

Points are drawn on voxel faces and range ends on purpose (the voxel of a
point on a face is floor((p - lo) / size): the upper voxel), beyond the
range, many in one voxel (max_points binds) and spread over many voxels
(max_voxels binds). Sites are drawn on grid borders, single sites, empty
inputs and full occupancy, with kernels, strides and paddings of 1-3.

Profiles: tests/conftest.py ("short" in CI, ROTE_HYPOTHESIS=long for 100x).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
import torch  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402
from test_sparse import DT, check_inverse, check_strided, check_subm, check_voxelize  # noqa: E402

from rote.geometry import sparse  # noqa: E402
from rote.geometry.sparse import SparseConv3d, SparseTensor, SubMConv3d  # noqa: E402


def examples(share: float):
    """`share` of the profile's max_examples (100 short, 10,000 long)."""
    return settings(max_examples=max(1, round(settings.default.max_examples * share)))


# ------------------------------------------------------------------ voxelization


@st.composite
def voxel_setup(draw):
    size = np.array([draw(st.sampled_from([0.25, 0.5, 1.0]) | st.floats(0.1, 2.0)) for _ in range(3)])
    lo = np.array([draw(st.sampled_from([0.0, -2.0, -1.5, 1e4])) for _ in range(3)])
    cells = np.array([draw(st.integers(1, 6)) for _ in range(3)])
    hi = lo + cells * size
    n = draw(st.integers(0, 80))
    # Whole and half voxels from lo (faces and centres), a little beyond the range, and anywhere.
    steps = hnp.arrays(np.float64, (n, 3), elements=st.integers(-2, 16).map(lambda k: k / 2) | st.floats(-1.0, 8.0))
    pts = lo + draw(steps) * size
    if n and draw(st.booleans()):
        pts[draw(hnp.arrays(np.int64, st.integers(1, n), elements=st.integers(0, n - 1)))] = pts[0]  # a crowded voxel
    extra = draw(st.integers(0, 2))
    pts = np.concatenate([pts, draw(hnp.arrays(np.float64, (n, extra), elements=st.floats(-1, 1)))], axis=1)
    pts = pts.astype(np.float32)
    return pts, tuple(size), tuple(lo) + tuple(hi), draw(st.integers(1, 5)), draw(st.integers(1, 60))


@examples(0.5)
@given(voxel_setup(), st.booleans())
def test_voxelize_and_mean_features_match_reference(setup, as_tensor):
    pts, size, rng, max_points, max_voxels = setup
    check_voxelize(torch.from_numpy(pts) if as_tensor else pts, size, rng, max_points, max_voxels)
    dz, dy, dx = sparse.voxel_grid_shape(size, rng)
    assert (dx, dy, dz) == tuple(int(round((rng[a + 3] - rng[a]) / size[a])) for a in range(3))


@examples(0.1)
@given(voxel_setup(), st.sampled_from([np.nan, np.inf, -np.inf]), st.data())
def test_voxelize_refuses_non_finite_points(setup, bad, data):
    pts, size, rng, max_points, max_voxels = setup
    pts = np.concatenate([pts, np.zeros((1, pts.shape[1]), np.float32)])
    pts[data.draw(st.integers(0, len(pts) - 1)), data.draw(st.integers(0, 2))] = bad
    with pytest.raises(ValueError, match="non-finite"):
        sparse.voxelize(pts, size, rng, max_points_per_voxel=max_points, max_voxels=max_voxels)


# ------------------------------------------------------------------ rule books


@st.composite
def site_sets(draw, max_side=5):
    shape = tuple(draw(st.integers(1, max_side)) for _ in range(3))
    batch = draw(st.integers(1, 2))
    cells = batch * math.prod(shape)
    how = draw(st.sampled_from(["random", "random", "borders", "full", "empty"]))
    if how == "full":
        flat = np.arange(cells)
    elif how == "empty":
        flat = np.zeros(0, np.int64)
    else:
        flat = draw(
            hnp.arrays(np.int64, st.integers(1, min(cells, 40)), elements=st.integers(0, cells - 1), unique=True)
        )
    b, rest = np.divmod(flat, math.prod(shape))
    z, rest = np.divmod(rest, shape[1] * shape[2])
    y, x = np.divmod(rest, shape[2])
    idx = np.stack([b, z, y, x], axis=1).reshape(-1, 4).astype(np.int32)
    if how == "borders":  # push every site onto a face of the grid
        axis = draw(hnp.arrays(np.int64, len(idx), elements=st.integers(1, 3)))
        top = draw(hnp.arrays(np.bool_, len(idx)))
        for i in range(len(idx)):
            idx[i, axis[i]] = shape[axis[i] - 1] - 1 if top[i] else 0
        idx = np.unique(idx, axis=0).astype(np.int32)
        idx = idx[draw(st.permutations(range(len(idx))))] if len(idx) > 1 else idx
    return idx, shape, batch


triples = st.tuples(st.integers(1, 3), st.integers(1, 3), st.integers(1, 3))


@examples(0.3)
@given(site_sets(), st.tuples(*[st.sampled_from([1, 3])] * 3), st.integers(0, 2**16))
def test_submanifold_rule_book_matches_dense_conv(sites, kernel, seed):
    idx, shape, batch = sites
    if len(idx) == 0:  # (the checks' gradients need a site; tests/test_sparse.py has the empty case)
        y = SubMConv3d(2, 3, kernel).to(DT)(SparseTensor(torch.zeros((0, 2), dtype=DT), idx, shape, batch))
        assert y.features.shape == (0, 3) and y.indices.shape == (0, 4)
        return
    check_subm(idx, shape, batch, kernel, cin=2, cout=3, seed=seed)


def _fits(shape, kernel, padding):
    return all(shape[a] + 2 * padding[a] >= kernel[a] for a in range(3))


@examples(0.3)
@given(site_sets(), triples, triples, st.tuples(*[st.integers(0, 2)] * 3), st.integers(0, 2**16))
def test_strided_and_inverse_rule_books_match_dense_conv(sites, kernel, stride, padding, seed):
    idx, shape, batch = sites
    if not _fits(shape, kernel, padding):
        x = SparseTensor(torch.zeros((len(idx), 2), dtype=DT), torch.from_numpy(idx), shape, batch)
        with pytest.raises(ValueError, match="larger than the padded"):
            SparseConv3d(2, 2, kernel, stride, padding).to(DT)(x)
        return
    if len(idx) == 0:
        y = SparseConv3d(2, 2, kernel, stride, padding).to(DT)(
            SparseTensor(torch.zeros((0, 2), dtype=DT), idx, shape, batch)
        )
        assert y.features.shape == (0, 2) and y.indices.shape == (0, 4)
        return
    y = SparseConv3d(2, 2, kernel, stride, padding).to(DT)(
        SparseTensor(torch.ones((len(idx), 2), dtype=DT), idx, shape, batch)
    )
    if len(y.indices) == 0:  # no input reaches an output cell (stride skips them): dense conv is 0 too
        dense = torch.nn.functional.conv3d(
            SparseTensor(torch.ones((len(idx), 1), dtype=DT), idx, shape, batch).to_dense(),
            torch.ones((1, 1, *kernel), dtype=DT),
            stride=stride,
            padding=padding,
        )
        assert torch.count_nonzero(dense) == 0
        return
    check_strided(idx, shape, batch, kernel, stride, padding, cin=2, cout=2, seed=seed)
    check_inverse(idx, shape, batch, kernel, stride, padding, seed=seed)


@examples(0.1)
@given(site_sets())
def test_rule_books_of_sites_given_in_any_order(sites):
    """The rule book depends on the set of sites, not on their order: the
    output of a permuted input is the same permutation of the output."""
    idx, shape, batch = sites
    hypothesis.assume(len(idx) > 1)
    feats = torch.randn(len(idx), 2, dtype=DT, generator=torch.Generator().manual_seed(0))
    conv = SubMConv3d(2, 2, 3).to(DT)
    perm = torch.randperm(len(idx), generator=torch.Generator().manual_seed(1))
    a = conv(SparseTensor(feats, torch.from_numpy(idx), shape, batch))
    b = conv(SparseTensor(feats[perm], torch.from_numpy(idx)[perm], shape, batch))
    torch.testing.assert_close(b.features, a.features[perm], rtol=1e-12, atol=1e-12)
