"""rote.geometry.sparse: sparse convolutions against dense torch convolutions (values and
gradients, float64), rule-book caching, and voxelization against a slow numpy
reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from _references import at_sites, dense_weight, reference_voxelize

from rote.geometry import sparse
from rote.geometry.sparse import SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d

DT = torch.float64
TOL = dict(rtol=1e-10, atol=1e-10)


# ------------------------------------------------------------------ helpers


def random_sites(rng, batch, shape, m):
    cells = batch * math.prod(shape)
    flat = rng.choice(cells, size=m, replace=False)
    b, rest = np.divmod(flat, math.prod(shape))
    z, rest = np.divmod(rest, shape[1] * shape[2])
    y, x = np.divmod(rest, shape[2])
    return np.stack([b, z, y, x], axis=1).astype(np.int32)


def make_input(rng, idx, shape, batch, channels):
    feats = torch.tensor(rng.standard_normal((idx.shape[0], channels)), dtype=DT, requires_grad=True)
    return SparseTensor(feats, torch.from_numpy(idx), shape, batch), feats


def grads(out, leaves, upstream):
    return torch.autograd.grad((out * upstream).sum(), leaves, allow_unused=False)


def layer(cls, *args, seed=0, **kw):
    torch.manual_seed(seed)
    return cls(*args, **kw).to(DT)


CONFIGS = [  # kernel, stride, padding
    ((3, 3, 3), (2, 2, 2), (1, 1, 1)),
    ((2, 2, 2), (2, 2, 2), (0, 0, 0)),
    ((3, 1, 1), (2, 1, 1), (0, 0, 0)),  # OpenPCDet's conv_out
    ((3, 3, 3), (1, 1, 1), (0, 0, 0)),
    ((3, 2, 3), (3, 2, 1), (2, 0, 1)),
]


# --------------------------------------------------------------- submanifold


def check_subm(idx, shape, batch, kernel, cin=3, cout=4, seed=0):
    rng = np.random.default_rng(seed)
    x, feats = make_input(rng, idx, shape, batch, cin)
    conv = layer(SubMConv3d, cin, cout, kernel, seed=seed)
    y = conv(x)
    assert torch.equal(y.indices, x.indices) and y.spatial_shape == x.spatial_shape
    dense = F.conv3d(x.to_dense(), dense_weight(conv), conv.bias, padding=tuple(k // 2 for k in kernel))
    ref = at_sites(dense, x.indices)
    torch.testing.assert_close(y.features, ref, **TOL)
    g = torch.tensor(rng.standard_normal(ref.shape), dtype=DT)
    got = grads(y.features, [feats, conv.weight, conv.bias], g)
    want = grads(ref, [feats, conv.weight, conv.bias], g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("kernel", [(3, 3, 3), (1, 3, 5), (1, 1, 1)])
def test_subm_matches_dense_conv(kernel):
    shape = (5, 6, 7)
    check_subm(random_sites(np.random.default_rng(1), 2, shape, 60), shape, 2, kernel)


def test_subm_border_sites_and_single_site():
    shape = (3, 4, 5)
    corners = np.array([[b, z, y, x] for b in (0, 1) for z in (0, 2) for y in (0, 3) for x in (0, 4)], np.int32)
    check_subm(corners, shape, 2, (3, 3, 3))
    check_subm(np.array([[0, 1, 2, 3]], np.int32), shape, 1, (3, 3, 3))
    check_subm(np.array([[2, 0, 0, 0]], np.int32), shape, 3, (3, 3, 3))  # only the last batch


def test_subm_dense_occupancy():
    shape = (3, 3, 3)  # every cell active
    check_subm(random_sites(np.random.default_rng(2), 1, shape, 27), shape, 1, (3, 3, 3))


# ------------------------------------------------------------------ strided


def check_strided(idx, shape, batch, kernel, stride, padding, cin=3, cout=2, seed=0):
    rng = np.random.default_rng(seed)
    x, feats = make_input(rng, idx, shape, batch, cin)
    conv = layer(SparseConv3d, cin, cout, kernel, stride, padding, seed=seed)
    y = conv(x)
    dense = F.conv3d(x.to_dense(), dense_weight(conv), None, stride=stride, padding=padding)
    assert y.spatial_shape == tuple(dense.shape[2:])
    # Output sites: exactly the cells reached by an active input, sorted.
    occupancy = F.conv3d(
        (x.to_dense().detach().abs().sum(1, keepdim=True) > 0).to(DT),
        torch.ones((1, 1, *kernel), dtype=DT), stride=stride, padding=padding,
    )  # fmt: skip
    reached = torch.nonzero(occupancy[:, 0] > 0).to(torch.int32)
    assert torch.equal(y.indices, reached)
    ref = at_sites(dense, y.indices) + conv.bias
    torch.testing.assert_close(y.features, ref, **TOL)
    # The dense output is zero off the sparse output sites.
    mask = torch.ones_like(dense, dtype=torch.bool)
    i = y.indices.long()
    mask[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]] = False
    assert torch.count_nonzero(dense[mask]) == 0
    g = torch.tensor(rng.standard_normal(ref.shape), dtype=DT)
    got = grads(y.features, [feats, conv.weight, conv.bias], g)
    want = grads(ref, [feats, conv.weight, conv.bias], g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, **TOL)
    return x, y, conv


@pytest.mark.parametrize("kernel,stride,padding", CONFIGS)
def test_strided_matches_dense_conv(kernel, stride, padding):
    shape = (6, 7, 8)
    check_strided(random_sites(np.random.default_rng(3), 2, shape, 70), shape, 2, kernel, stride, padding)


def test_strided_borders_with_padding_and_single_site():
    shape = (4, 5, 6)
    corners = np.array([[b, z, y, x] for b in (0, 1) for z in (0, 3) for y in (0, 4) for x in (0, 5)], np.int32)
    check_strided(corners, shape, 2, (3, 3, 3), (2, 2, 2), (1, 1, 1))
    check_strided(corners, shape, 2, (3, 3, 3), (1, 1, 1), (2, 2, 2))
    check_strided(np.array([[0, 3, 4, 5]], np.int32), shape, 1, (3, 3, 3), (2, 2, 2), (1, 1, 1))


# ------------------------------------------------------------------ inverse


def check_inverse(idx, shape, batch, kernel, stride, padding, seed=0):
    rng = np.random.default_rng(seed)
    x, _ = make_input(rng, idx, shape, batch, 3)
    down = layer(SparseConv3d, 3, 2, kernel, stride, padding, indice_key="down", seed=seed)
    y = down(x)
    # Fresh leaf features on the downsampled sites, to test the inverse alone.
    yf = torch.tensor(rng.standard_normal(y.features.shape), dtype=DT, requires_grad=True)
    y = y.replace_feature(yf)
    up = layer(SparseInverseConv3d, 2, 5, kernel, indice_key="down", seed=seed + 1)
    z = up(y)
    assert torch.equal(z.indices, x.indices) and z.spatial_shape == x.spatial_shape
    out_pad = tuple(shape[a] - ((y.spatial_shape[a] - 1) * stride[a] - 2 * padding[a] + kernel[a]) for a in range(3))
    w = up.weight.reshape(*kernel, 2, 5).permute(3, 4, 0, 1, 2)  # conv_transpose3d: (Cin, Cout, k...)
    dense = F.conv_transpose3d(y.to_dense(), w, up.bias, stride=stride, padding=padding, output_padding=out_pad)
    assert tuple(dense.shape[2:]) == shape
    ref = at_sites(dense, x.indices)
    torch.testing.assert_close(z.features, ref, **TOL)
    g = torch.tensor(rng.standard_normal(ref.shape), dtype=DT)
    got = grads(z.features, [yf, up.weight, up.bias], g)
    want = grads(ref, [yf, up.weight, up.bias], g)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, **TOL)


@pytest.mark.parametrize("kernel,stride,padding", CONFIGS)
def test_inverse_matches_dense_conv_transpose(kernel, stride, padding):
    shape = (6, 7, 8)
    check_inverse(random_sites(np.random.default_rng(4), 2, shape, 70), shape, 2, kernel, stride, padding)


def test_inverse_border_sites():
    shape = (5, 4, 6)
    corners = np.array([[b, z, y, x] for b in (0, 1) for z in (0, 4) for y in (0, 3) for x in (0, 5)], np.int32)
    check_inverse(corners, shape, 2, (3, 3, 3), (2, 2, 2), (1, 1, 1))


# -------------------------------------------------------- empty and errors


def test_empty_input_through_every_layer():
    x = SparseTensor(torch.zeros((0, 3), dtype=DT, requires_grad=True), torch.zeros((0, 4), dtype=torch.int32),
                     (4, 4, 4), 2)  # fmt: skip
    y = layer(SubMConv3d, 3, 4, 3, indice_key="s")(x)
    y = layer(SparseConv3d, 4, 5, 3, 2, 1, indice_key="d")(y)
    up = layer(SparseInverseConv3d, 5, 2, 3, indice_key="d")
    z = up(y)
    assert y.features.shape == (0, 5) and y.spatial_shape == (2, 2, 2)
    assert z.features.shape == (0, 2) and z.spatial_shape == (4, 4, 4)
    assert torch.count_nonzero(z.to_dense()) == 0 and z.to_dense().shape == (2, 2, 4, 4, 4)
    z.features.sum().backward()  # no pair: only the bias is in the graph, with a zero gradient
    assert torch.equal(up.bias.grad, torch.zeros(2, dtype=DT))


def test_rule_books_are_cached_and_checked():
    rng = np.random.default_rng(5)
    shape = (5, 5, 5)
    x, _ = make_input(rng, random_sites(rng, 1, shape, 30), shape, 1, 3)
    a, b = layer(SubMConv3d, 3, 3, 3, indice_key="s1"), layer(SubMConv3d, 3, 3, 3, indice_key="s1")
    y = a(x)
    entry = x.rules["s1"]
    b(y)
    assert y.rules is x.rules and x.rules["s1"] is entry  # reused, not rebuilt
    with pytest.raises(ValueError, match="cached"):
        layer(SubMConv3d, 3, 3, 5, indice_key="s1")(y)  # other kernel under the same key
    other, _ = make_input(rng, random_sites(rng, 1, shape, 30), shape, 1, 3)
    other.rules = x.rules
    with pytest.raises(ValueError, match="cached"):
        a(other)  # other sites under the same key
    with pytest.raises(ValueError, match="names no SparseConv3d"):
        layer(SparseInverseConv3d, 3, 3, 3, indice_key="s1")(y)
    with pytest.raises(ValueError, match="names no SparseConv3d"):
        layer(SparseInverseConv3d, 3, 3, 3, indice_key="nothing")(y)
    d = layer(SparseConv3d, 3, 3, 3, 2, 1, indice_key="d")(y)
    with pytest.raises(ValueError, match="kernel_size"):
        layer(SparseInverseConv3d, 3, 3, 2, indice_key="d")(d)
    with pytest.raises(ValueError, match="input sites differ"):
        layer(SparseInverseConv3d, 3, 3, 3, indice_key="d")(y)


def test_bad_inputs_raise_value_error():
    f = torch.zeros((2, 3), dtype=DT)
    with pytest.raises(ValueError, match="same site"):
        SparseTensor(f, [[0, 1, 1, 1], [0, 1, 1, 1]], (4, 4, 4), 1)
    with pytest.raises(ValueError, match="column z"):
        SparseTensor(f, [[0, 1, 1, 1], [0, 4, 1, 1]], (4, 4, 4), 1)
    with pytest.raises(ValueError, match="column batch"):
        SparseTensor(f, [[0, 1, 1, 1], [1, 2, 1, 1]], (4, 4, 4), 1)
    with pytest.raises(ValueError, match="shape"):
        SparseTensor(f, [[0, 1, 1, 1]], (4, 4, 4), 1)
    with pytest.raises(ValueError, match="integers"):
        SparseTensor(f, torch.zeros((2, 4)), (4, 4, 4), 1)
    with pytest.raises(ValueError, match="odd"):
        SubMConv3d(3, 3, 2)
    with pytest.raises(ValueError, match="stride"):
        SparseConv3d(3, 3, 3, stride=0)
    x = SparseTensor(f, [[0, 1, 1, 1], [0, 2, 1, 1]], (4, 4, 4), 1)
    with pytest.raises(ValueError, match="channels"):
        layer(SubMConv3d, 4, 3, 3)(x)
    with pytest.raises(ValueError, match="larger than the padded"):
        layer(SparseConv3d, 3, 3, 5)(x)
    with pytest.raises(ValueError, match="weights"):
        SubMConv3d(3, 3, 3)(x)  # float32 weights, float64 features


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gpu_matches_cpu():
    rng = np.random.default_rng(6)
    shape = (8, 8, 8)
    idx = random_sites(rng, 2, shape, 100)
    feats = torch.tensor(rng.standard_normal((100, 3)), dtype=DT)
    conv = layer(SparseConv3d, 3, 4, 3, 2, 1, indice_key="d")
    sub = layer(SubMConv3d, 4, 4, 3)
    inv = layer(SparseInverseConv3d, 4, 2, 3, indice_key="d")
    outs = []
    for dev in ("cpu", "cuda"):
        for m in (conv, sub, inv):
            m.to(dev)
        f = feats.to(dev).requires_grad_(True)
        z = inv(sub(conv(SparseTensor(f, torch.from_numpy(idx), shape, 2))))
        z.features.square().sum().backward()
        outs.append((z.features.detach().cpu(), f.grad.cpu(), conv.weight.grad.cpu()))
        for m in (conv, sub, inv):
            m.zero_grad()
    for a, b in zip(*outs):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


# ------------------------------------------------------------- voxelization


def check_voxelize(points, voxel_size, point_range, max_points, max_voxels):
    v = sparse.voxelize(points, voxel_size, point_range, max_points_per_voxel=max_points, max_voxels=max_voxels)
    points = np.asarray(points)
    feats, coords, counts, rows = reference_voxelize(points, voxel_size, point_range, max_points, max_voxels)
    assert v.features.dtype == torch.float32 and v.coords.dtype == torch.int32 and v.num_points.dtype == torch.int32
    np.testing.assert_array_equal(v.features.numpy(), feats)
    np.testing.assert_array_equal(v.coords.numpy(), coords)
    np.testing.assert_array_equal(v.num_points.numpy(), counts)
    mean = sparse.mean_voxel_features(v.features, v.num_points)
    want = np.array([points[r].astype(np.float64).mean(0) for r in rows]).reshape(-1, points.shape[1])
    np.testing.assert_allclose(mean.numpy(), want, rtol=1e-6, atol=1e-6)
    return v


def test_voxelize_random_matches_reference():
    rng = np.random.default_rng(7)
    pts = rng.uniform(-3, 3, (3000, 4)).astype(np.float32)
    pts[::7] = pts[3]  # many copies of one point: a crowded voxel
    spec = ((0.4, 0.5, 0.3), (-2.0, -2.5, -1.5, 2.0, 2.5, 1.5))
    v = check_voxelize(pts, *spec, max_points=5, max_voxels=100000)
    assert v.num_points.max() == 5  # max points binds
    v = check_voxelize(pts, *spec, max_points=32, max_voxels=25)
    assert v.features.shape[0] == 25  # max voxels binds
    check_voxelize(torch.from_numpy(pts), *spec, max_points=3, max_voxels=200)  # tensor input


def test_voxelize_boundaries_order_and_outside_points():
    spec = ((0.5, 0.5, 0.5), (0.0, 0.0, 0.0, 2.0, 2.0, 2.0))
    xs = [1.5, 0.0, 0.5, 2.0, 1.9999999, -1e-7, 1.0, 100.0]  # faces, both range ends, far outside
    pts = np.array([[x, 0.5, 1.0] for x in xs], np.float32)
    v = check_voxelize(pts, *spec, max_points=2, max_voxels=10)
    # First-seen order: the voxel of x = 1.5 comes first; x = 2.0, -1e-7, 100 are dropped.
    np.testing.assert_array_equal(v.coords[:, 2].numpy(), [3, 0, 1, 2])
    np.testing.assert_array_equal(v.num_points.numpy(), [2, 1, 1, 1])  # x = 1.9999999 joins x = 1.5
    empty = check_voxelize(np.zeros((0, 3), np.float32), *spec, max_points=4, max_voxels=10)
    assert empty.features.shape == (0, 4, 3)
    outside = check_voxelize(np.full((5, 3), -1.0, np.float32), *spec, max_points=4, max_voxels=10)
    assert outside.features.shape[0] == 0


def test_voxel_grid_shape_is_zyx():
    assert sparse.voxel_grid_shape((0.05, 0.05, 0.1), (0, -40, -3, 70.4, 40, 1)) == (40, 1600, 1408)


def test_voxelize_rejects_bad_input():
    ok = dict(max_points_per_voxel=4, max_voxels=10)
    spec = ((0.5, 0.5, 0.5), (0, 0, 0, 1, 1, 1))
    pts = np.array([[0.1, 0.2, 0.3], [np.nan, 0.0, 0.0]], np.float32)
    with pytest.raises(ValueError, match="non-finite"):
        sparse.voxelize(pts, *spec, **ok)
    good = pts[:1]
    for size in [(0.0, 0.5, 0.5), (-1, 1, 1), (0.5, 0.5), (np.inf, 1, 1), "abc"]:
        with pytest.raises(ValueError, match="voxel_size"):
            sparse.voxelize(good, size, spec[1], **ok)
    for rng in [(0, 0, 1, 1, 1, 0), (0, 0, 0, 1, 1), (0, 0, 0, np.nan, 1, 1)]:
        with pytest.raises(ValueError, match="point_range"):
            sparse.voxelize(good, spec[0], rng, **ok)
    with pytest.raises(ValueError, match="holds no voxel"):
        sparse.voxelize(good, (1.0, 1.0, 1.0), (0, 0, 0, 0.4, 1, 1), **ok)
    with pytest.raises(ValueError, match="2\\^20"):
        sparse.voxelize(good, (1e-7, 1, 1), (0, 0, 0, 1, 1, 1), **ok)
    for bad in [
        dict(max_points_per_voxel=0, max_voxels=10),
        dict(max_points_per_voxel=4, max_voxels=0),
        dict(max_points_per_voxel=True, max_voxels=10),
        dict(max_points_per_voxel=4, max_voxels=2.5),
    ]:
        with pytest.raises(ValueError, match="max_"):
            sparse.voxelize(good, *spec, **bad)
    with pytest.raises(ValueError, match="shape"):
        sparse.voxelize(np.zeros((3, 2), np.float32), *spec, **ok)
    with pytest.raises(ValueError, match="num_points"):
        sparse.mean_voxel_features(np.zeros((2, 4, 3), np.float32), np.array([1, 5]))
    with pytest.raises(ValueError, match="num_points"):
        sparse.mean_voxel_features(np.zeros((2, 4, 3), np.float32), np.array([1]))
