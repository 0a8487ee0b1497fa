"""rote.geometry.ops against naive float64 references on random and adversarial inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from _references import ref_ball_query, ref_fps, ref_inside, ref_roi_pool, ref_three_nn  # naive references

from rote.geometry import boxes as rote_boxes
from rote.geometry import ops

# ----------------------------------------------------------------- helpers


def random_boxes(rng, k, spread):
    b = np.zeros((k, 7))
    b[:, :2] = rng.uniform(-spread, spread, (k, 2))
    b[:, 2] = rng.uniform(-1, 1, k)
    b[:, 3] = rng.uniform(0.5, 5.0, k)
    b[:, 4] = rng.uniform(0.5, 3.0, k)
    b[:, 5] = rng.uniform(0.5, 2.5, k)
    b[:, 6] = rng.uniform(-math.pi, math.pi, k)
    return b


def lidar_like(gen: torch.Generator, b: int, n: int) -> torch.Tensor:
    """A scan-like cloud: dense near the origin, sparse far away, a ground plane."""
    r = torch.rand(b, n, generator=gen) ** 2 * 40.0
    a = torch.rand(b, n, generator=gen) * 2 * math.pi
    z = torch.where(torch.rand(b, n, generator=gen) < 0.5, torch.zeros(b, n), torch.rand(b, n, generator=gen) * 2)
    return torch.stack([r * torch.cos(a), r * torch.sin(a), z - 1.6], dim=-1)


# ----------------------------------------------------------- furthest points


@pytest.mark.parametrize("n,npoint,threads", [(500, 64, None), (2000, 2000, None), (10000, 300, 2), (10000, 300, 1)])
def test_fps_matches_reference(n, npoint, threads):
    gen = torch.Generator().manual_seed(n + npoint)
    xyz = torch.rand(2, n, 3, generator=gen) * 10
    got = ops.furthest_point_sample(xyz, npoint, num_threads=threads)
    assert got.dtype == torch.int64 and got.shape == (2, npoint)
    for b in range(2):
        assert torch.equal(got[b], ref_fps(xyz[b], npoint))
    # one cloud alone (the point-parallel path when n is large) gives the same rows
    assert torch.equal(ops.furthest_point_sample(xyz[1:], npoint, num_threads=threads), got[1:])
    if npoint == n:
        assert torch.equal(torch.sort(got[0]).values, torch.arange(n))


def test_fps_unbatched_and_float64():
    gen = torch.Generator().manual_seed(3)
    xyz = torch.rand(300, 3, generator=gen, dtype=torch.float64) * 5
    got = ops.furthest_point_sample(xyz, 40)
    assert got.shape == (40,)
    assert torch.equal(got, ref_fps(xyz, 40))
    assert torch.equal(got, ops.furthest_point_sample(xyz.float(), 40))


def test_fps_duplicates_and_identical_points():
    # All points identical: every distance is 0, so index 0 is taken every time.
    same = torch.full((1, 50, 3), 2.5)
    assert torch.equal(ops.furthest_point_sample(same, 50)[0], torch.zeros(50, dtype=torch.int64))
    # Three distinct locations, each repeated: the three first copies, then
    # index 0 (the lowest index at distance 0).
    base = torch.tensor([[0.0, 0, 0], [10.0, 0, 0], [0.0, 5, 0]])
    xyz = base.repeat(4, 1)  # rows 0, 1, 2 distinct; 3.. copies
    got = ops.furthest_point_sample(xyz, 6)
    assert got.tolist() == [0, 1, 2, 0, 0, 0]
    assert torch.equal(got, ref_fps(xyz, 6))
    # Ties between distinct points at the same distance go to the lowest index.
    square = torch.tensor([[0.0, 0, 0], [1.0, 1, 0], [1.0, -1, 0], [-1.0, 1, 0], [-1.0, -1, 0]])
    # After 0 and 1, points 2, 3 and 4 are all at squared distance 2.
    assert ops.furthest_point_sample(square, 3).tolist() == [0, 1, 2]
    gen = torch.Generator().manual_seed(4)
    noisy = torch.randint(0, 4, (400, 3), generator=gen).float()  # many duplicates and ties
    assert torch.equal(ops.furthest_point_sample(noisy, 100), ref_fps(noisy, 100))


def test_fps_far_from_origin():
    gen = torch.Generator().manual_seed(5)
    xyz = torch.rand(1, 700, 3, generator=gen) * 20 + torch.tensor([5e4, -3e4, 10.0])
    assert torch.equal(ops.furthest_point_sample(xyz, 100)[0], ref_fps(xyz[0], 100))


# ----------------------------------------------------------------- ball query


@pytest.mark.parametrize("radius,nsample", [(0.5, 16), (1.5, 32), (4.0, 8), (1e-5, 4)])
def test_ball_query_matches_reference(radius, nsample):
    gen = torch.Generator().manual_seed(int(radius * 10) + nsample)
    xyz = lidar_like(gen, 2, 3000)
    new_xyz = torch.cat([xyz[:, :300], torch.rand(2, 100, 3, generator=gen) * 80 - 40], dim=1)
    idx, found = ops.ball_query(xyz, new_xyz, radius, nsample)
    assert idx.dtype == torch.int64 and idx.shape == (2, 400, nsample)
    assert found.dtype == torch.bool and found.shape == (2, 400)
    for b in range(2):
        want_idx, want_found = ref_ball_query(xyz[b], new_xyz[b], radius, nsample)
        assert torch.equal(idx[b], want_idx)
        assert torch.equal(found[b], want_found)
        # batched == per item
        one_idx, one_found = ops.ball_query(xyz[b], new_xyz[b], radius, nsample)
        assert torch.equal(one_idx, idx[b]) and torch.equal(one_found, found[b])
    if radius >= 1.5:
        assert (idx[..., -1] != idx[..., 0]).any()  # some rows are full
    assert found[:, :300].all()  # the centres are points themselves


def test_ball_query_exactly_at_radius_is_outside():
    xyz = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [0.5, 0, 0], [0.0, 0, -1.0], [0.0, 0, 0.999]])
    idx, found = ops.ball_query(xyz, torch.zeros(1, 3), 1.0, 5)
    assert found.tolist() == [True]
    assert idx[0].tolist() == [0, 3, 5, 0, 0]  # the points at distance exactly 1 are left out
    # Radius just above 1 (in double): they are in.
    idx, _ = ops.ball_query(xyz, torch.zeros(1, 3), 1.0 + 1e-12, 6)
    assert idx[0].tolist() == [0, 1, 2, 3, 4, 5]


def test_ball_query_padding_duplicates_and_empty_rows():
    xyz = torch.tensor([[5.0, 5, 5]] * 3 + [[0.0, 0, 0]] * 2 + [[5.0, 5, 5]])
    centres = torch.tensor([[5.0, 5, 5], [0.0, 0, 0.1], [100.0, 0, 0]])
    idx, found = ops.ball_query(xyz, centres, 0.5, 8)
    assert idx.tolist() == [[0, 1, 2, 5, 0, 0, 0, 0], [3, 4, 3, 3, 3, 3, 3, 3], [0] * 8]
    assert found.tolist() == [True, True, False]
    # all points identical, nsample below and above the count
    same = torch.zeros(1, 20, 3)
    idx, found = ops.ball_query(same, torch.zeros(1, 2, 3), 0.1, 5)
    assert torch.equal(idx, torch.arange(5).expand(1, 2, 5)) and found.all()
    idx, _ = ops.ball_query(same, torch.zeros(1, 1, 3), 0.1, 30)
    assert idx[0, 0].tolist() == list(range(20)) + [0] * 10


def test_ball_query_tiny_radius_on_a_wide_cloud():
    # A radius tiny against the span (10^7 radii wide) still finds the close pairs.
    gen = torch.Generator().manual_seed(7)
    xyz = torch.rand(1, 2000, 3, generator=gen) * 1000
    xyz[0, 1000:1010] = xyz[0, 5] + torch.tensor([1e-4, 0.0, 0.0])
    new_xyz = xyz[:, :50]
    idx, found = ops.ball_query(xyz, new_xyz, 2e-4, 4)
    want_idx, want_found = ref_ball_query(xyz[0], new_xyz[0], 2e-4, 4)
    assert torch.equal(idx[0], want_idx) and torch.equal(found[0], want_found)
    assert idx[0, 5].tolist() == [5, 1000, 1001, 1002]


# ------------------------------------------------------------------ three nn


@pytest.mark.parametrize("m", [1, 2, 3, 4, 50, 2000])
def test_three_nn_matches_reference(m):
    gen = torch.Generator().manual_seed(m)
    known = lidar_like(gen, 2, m)
    unknown = torch.cat([lidar_like(gen, 2, 500), known[:, : min(m, 20)]], dim=1)
    dist, idx = ops.three_nn(unknown, known)
    assert dist.dtype == torch.float32 and idx.dtype == torch.int64 and idx.shape == (2, unknown.shape[1], 3)
    for b in range(2):
        want_dist, want_idx = ref_three_nn(unknown[b], known[b])
        assert torch.equal(idx[b], want_idx)
        assert torch.equal(dist[b], want_dist)
        one_dist, one_idx = ops.three_nn(unknown[b], known[b])
        assert torch.equal(one_idx, idx[b]) and torch.equal(one_dist, dist[b])
    if m == 1:
        assert (idx == 0).all()
    if m == 2:
        assert torch.equal(idx[..., 2], idx[..., 1])


def test_three_nn_ties_and_duplicates():
    known = torch.tensor([[1.0, 0, 0], [0.0, 1, 0], [-1.0, 0, 0], [0.0, -1, 0], [1.0, 0, 0]])
    dist, idx = ops.three_nn(torch.zeros(1, 3), known)
    assert idx.tolist() == [[0, 1, 2]] and dist.tolist() == [[1.0, 1.0, 1.0]]
    dist, idx = ops.three_nn(torch.tensor([[2.0, 0, 0]]), known)
    assert idx.tolist() == [[0, 4, 1]]
    same = torch.zeros(1, 6, 3)
    dist, idx = ops.three_nn(same, same)
    assert (idx == torch.tensor([0, 1, 2])).all() and (dist == 0).all()


def test_three_interpolate_weights():
    gen = torch.Generator().manual_seed(9)
    dist = torch.rand(2, 100, 3, generator=gen, dtype=torch.float64)
    dist[0, 0] = torch.tensor([0.0, 1.0, 2.0])
    w = ops.three_interpolate_weights(dist)
    inv = 1.0 / (dist + 1e-8)
    torch.testing.assert_close(w, inv / inv.sum(-1, keepdim=True), rtol=0, atol=0)
    torch.testing.assert_close(w.sum(-1), torch.ones(2, 100, dtype=torch.float64))
    assert w[0, 0, 0] > 0.999999
    d, _ = ops.three_nn(torch.rand(1, 10, 3), torch.rand(1, 1, 3))  # m = 1: equal thirds
    torch.testing.assert_close(ops.three_interpolate_weights(d), torch.full((1, 10, 3), 1 / 3))
    with pytest.raises(ValueError, match="non-negative"):
        ops.three_interpolate_weights(torch.tensor([[1.0, -1.0, 2.0]]))
    with pytest.raises(ValueError, match="non-negative"):
        ops.three_interpolate_weights(torch.tensor([[1.0, math.nan, 2.0]]))
    with pytest.raises(ValueError, match="floating"):
        ops.three_interpolate_weights(torch.ones(2, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="torch tensor"):
        ops.three_interpolate_weights(np.ones((2, 3)))


# ------------------------------------------------------------------- RoI pool


@pytest.mark.parametrize("enlarge,num_sampled", [(0.0, 16), (1.0, 64), (0.3, 512)])
def test_roi_pool_matches_reference(enlarge, num_sampled):
    rng = np.random.default_rng(int(enlarge * 10) + num_sampled)
    points = rng.uniform(-12, 12, (3, 6000, 3)).astype(np.float32)
    points[..., 2] = rng.uniform(-2, 2, (3, 6000))
    boxes = np.stack([random_boxes(rng, 40, 10.0) for _ in range(3)])
    boxes[:, 0] = [30.0, 30.0, 0.0, 1.0, 1.0, 1.0, 0.0]  # empty
    boxes[:, 1] = [0.0, 0.0, 0.0, 20.0, 16.0, 3.0, 0.1]  # thousands of points
    idx, empty = ops.roi_pool_indices(torch.from_numpy(points), torch.from_numpy(boxes), num_sampled, enlarge=enlarge)
    assert idx.dtype == torch.int64 and idx.shape == (3, 40, num_sampled)
    assert empty.dtype == torch.bool and empty.shape == (3, 40)
    counts = []
    for b in range(3):
        want_idx, want_empty = ref_roi_pool(points[b], boxes[b], num_sampled, enlarge)
        np.testing.assert_array_equal(idx[b].numpy(), want_idx)
        np.testing.assert_array_equal(empty[b].numpy(), want_empty)
        one_idx, one_empty = ops.roi_pool_indices(
            torch.from_numpy(points[b]), torch.from_numpy(boxes[b]), num_sampled, enlarge=enlarge
        )
        assert torch.equal(one_idx, idx[b]) and torch.equal(one_empty, empty[b])
        counts += [ref_inside(points[b], box, enlarge).sum() for box in boxes[b]]
    assert empty[:, 0].all()
    counts = np.array(counts)
    assert (counts > num_sampled).any() and ((counts > 0) & (counts < num_sampled)).any()


def test_roi_pool_faces_and_enlargement():
    # Axis-aligned box centred at (1, 0, 0), size (2, 2, 2); with enlarge 0.5
    # its faces are at x = -0.5, 2.5, y = +-1.5, z = +-1.5.
    box = torch.tensor([[1.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    pts = torch.tensor(
        [
            [2.5, 0.0, 0.0],  # 0: on the +x face of the enlarged box: out (strict)
            [1.0, -1.5, 0.0],  # 1: on the -y face: out
            [1.0, 0.0, 1.5],  # 2: on the top face: in (inclusive)
            [1.0, 0.0, -1.5],  # 3: on the bottom face: in
            [2.4, 1.4, 1.4],  # 4: in the enlarged box only
            [1.0, 0.0, 0.0],  # 5: centre
            [1.0, 0.0, 1.5001],  # 6: above
        ]
    )
    idx, empty = ops.roi_pool_indices(pts, box, 6, enlarge=0.5)
    assert idx.tolist() == [[2, 3, 4, 5, 2, 3]] and empty.tolist() == [False]
    idx, _ = ops.roi_pool_indices(pts, box, 3, enlarge=0.0)
    assert idx.tolist() == [[5, 5, 5]]  # without enlargement only the centre is inside
    np.testing.assert_array_equal(idx[0, :1].numpy(), rote_boxes.box_point_indices(pts.numpy(), box.numpy())[0])


def test_roi_pool_rotated_boxes():
    # A long thin box rotated by 90 degrees covers y, not x.
    box = torch.tensor([[0.0, 0.0, 0.0, 10.0, 1.0, 1.0, math.pi / 2]])
    pts = torch.tensor([[0.0, 4.0, 0.0], [4.0, 0.0, 0.0], [0.0, -4.0, 0.0], [0.3, 0.0, 0.0]])
    idx, _ = ops.roi_pool_indices(pts, box, 3, enlarge=0.0)
    assert idx.tolist() == [[0, 2, 3]]
    rng = np.random.default_rng(11)
    points = rng.uniform(-8, 8, (4000, 3)).astype(np.float32)
    boxes = random_boxes(rng, 60, 6.0)
    boxes[:, 6] = rng.choice([math.pi / 4, -math.pi / 3, 2.5, math.pi], 60)
    idx, empty = ops.roi_pool_indices(torch.from_numpy(points), torch.from_numpy(boxes), 32, enlarge=0.2)
    want_idx, want_empty = ref_roi_pool(points, boxes, 32, 0.2)
    np.testing.assert_array_equal(idx.numpy(), want_idx)
    np.testing.assert_array_equal(empty.numpy(), want_empty)


def test_roi_pool_random_subsets():
    gen = torch.Generator().manual_seed(12)
    pts = torch.rand(1, 10, 3, generator=gen)  # all inside the box below
    boxes = torch.tensor([[0.5, 0.5, 0.5, 2.0, 2.0, 2.0, 0.0]]).repeat(1, 3000, 1)
    idx, empty = ops.roi_pool_indices(pts, boxes, 3, enlarge=0.0, seed=123)
    assert not empty.any()
    rows = idx[0]
    assert (rows[:, 1:] > rows[:, :-1]).all()  # distinct, in index order
    assert ((rows >= 0) & (rows < 10)).all()
    # every point is drawn with probability 3/10 (sd ~0.008 over 3000 boxes)
    freq = torch.bincount(rows.flatten(), minlength=10).double() / 3000
    assert (freq - 0.3).abs().max() < 0.04
    assert len({tuple(r) for r in rows.tolist()}) > 100  # boxes draw independently
    # deterministic, thread-independent, seed-dependent
    again, _ = ops.roi_pool_indices(pts, boxes, 3, enlarge=0.0, seed=123, num_threads=1)
    assert torch.equal(again, idx)
    other, _ = ops.roi_pool_indices(pts, boxes, 3, enlarge=0.0, seed=124)
    assert not torch.equal(other, idx)
    # with fewer points than num_sampled the seed changes nothing
    few, _ = ops.roi_pool_indices(pts, boxes[:, :2], 25, enlarge=0.0, seed=5)
    assert torch.equal(few, ops.roi_pool_indices(pts, boxes[:, :2], 25, enlarge=0.0)[0])
    assert few[0, 0].tolist() == list(range(10)) * 2 + list(range(5))


def test_roi_pool_no_boxes_and_no_points_inside():
    pts = torch.rand(2, 100, 3)
    idx, empty = ops.roi_pool_indices(pts, torch.zeros(2, 0, 7), 8)
    assert idx.shape == (2, 0, 8) and empty.shape == (2, 0)
    far_and_flat = torch.tensor([[50.0, 0, 0, 1, 1, 1, 0], [0.5, 0.5, 0.5, 0, 0, 0, 0]])
    idx, empty = ops.roi_pool_indices(pts[0], far_and_flat, 4, enlarge=0.0)
    assert idx.tolist() == [[0] * 4, [0] * 4] and empty.tolist() == [True, True]
    # the default enlargement (1 m per side) turns the zero-size box into a 2 m cube
    idx, empty = ops.roi_pool_indices(pts[0], far_and_flat, 4)
    assert idx.tolist() == [[0] * 4, [0, 1, 2, 3]] and empty.tolist() == [True, False]


# ------------------------------------------------------------------------ NMS


def test_nms_delegates_to_rote_boxes():
    rng = np.random.default_rng(13)
    boxes = random_boxes(rng, 200, 8.0)
    scores = rng.uniform(size=200)
    scores[10:20] = scores[0]  # ties
    kept = ops.nms(torch.from_numpy(boxes).float(), torch.from_numpy(scores), 0.3)
    assert kept.dtype == torch.int64
    want = rote_boxes.nms(boxes.astype(np.float32).astype(np.float64), scores, 0.3, mode="bev")
    np.testing.assert_array_equal(kept.numpy(), want)
    assert 0 < len(kept) < 200
    np.testing.assert_array_equal(
        ops.nms(torch.from_numpy(boxes).float(), torch.from_numpy(scores), 0.3, max_keep=5).numpy(), want[:5]
    )
    assert ops.nms(torch.zeros(0, 7), torch.zeros(0), 0.5).shape == (0,)
    with pytest.raises(ValueError, match="scores"):
        ops.nms(torch.zeros(3, 7), torch.zeros(2), 0.5)
    with pytest.raises(ValueError, match="iou_threshold"):
        ops.nms(torch.zeros(3, 7), torch.zeros(3), 1.5)


# --------------------------------------------------------------------- input


def test_cpu_float32_input_is_not_copied():
    xyz = torch.rand(2, 50, 3)
    arr, device, unbatched = ops._as_cloud(xyz, "xyz")
    assert np.shares_memory(arr, xyz.numpy()) and device.type == "cpu" and not unbatched
    arr, _, unbatched = ops._as_cloud(xyz.double(), "xyz")
    assert arr.dtype == np.float32 and unbatched is False


def test_bad_input_raises_value_error():
    xyz = torch.rand(2, 20, 3)
    bad = {
        "shape": [torch.rand(2, 20, 4), torch.rand(20), torch.rand(1, 2, 20, 3)],
        "float32 or float64": [torch.ones(2, 20, 3, dtype=torch.int32), torch.rand(2, 20, 3).half()],
        "empty": [torch.zeros(0, 20, 3), torch.zeros(2, 0, 3), torch.zeros(0, 3)],
    }
    for match, inputs in bad.items():
        for x in inputs:
            with pytest.raises(ValueError, match=match):
                ops.furthest_point_sample(x, 1)
            with pytest.raises(ValueError, match=match):
                ops.ball_query(x, x, 1.0, 4)
            with pytest.raises(ValueError, match=match):
                ops.three_nn(x, xyz)
            with pytest.raises(ValueError, match=match):
                ops.roi_pool_indices(x, torch.zeros(2, 1, 7), 4)
    for v in (math.nan, math.inf, -math.inf):
        x = xyz.clone()
        x[1, 7, 2] = v
        with pytest.raises(ValueError, match=r"non-finite.*\[1, 7\]"):
            ops.furthest_point_sample(x, 2)
        with pytest.raises(ValueError, match="non-finite"):
            ops.ball_query(xyz, x, 1.0, 2)
        with pytest.raises(ValueError, match="non-finite"):
            ops.three_nn(xyz, x)
        with pytest.raises(ValueError, match="non-finite"):
            ops.roi_pool_indices(x, torch.zeros(2, 1, 7), 2)
    with pytest.raises(ValueError, match="float32 range"):
        ops.furthest_point_sample(torch.tensor([[1e300, 0.0, 0.0]], dtype=torch.float64), 1)
    with pytest.raises(ValueError, match="could not be converted"):
        ops.furthest_point_sample([[1, 2, 3], [1, 2]], 1)

    with pytest.raises(ValueError, match="larger than the number of points"):
        ops.furthest_point_sample(xyz, 21)
    for npoint in (0, -1, 2.5, True, "3"):
        with pytest.raises(ValueError, match="npoint"):
            ops.furthest_point_sample(xyz, npoint)
    for radius in (0.0, -1.0, math.nan, math.inf, "a"):
        with pytest.raises(ValueError, match="radius"):
            ops.ball_query(xyz, xyz, radius, 4)
    for nsample in (0, -3, 1.5):
        with pytest.raises(ValueError, match="nsample"):
            ops.ball_query(xyz, xyz, 1.0, nsample)
    with pytest.raises(ValueError, match="batch sizes"):
        ops.ball_query(xyz, torch.rand(3, 5, 3), 1.0, 4)
    with pytest.raises(ValueError, match="both"):
        ops.ball_query(xyz, xyz[0], 1.0, 4)
    with pytest.raises(ValueError, match="batch sizes"):
        ops.three_nn(xyz, torch.rand(1, 5, 3))
    with pytest.raises(ValueError, match="num_threads"):
        ops.furthest_point_sample(xyz, 2, num_threads=0)

    pts = xyz[0]
    box = torch.tensor([[0.0, 0, 0, 1, 1, 1, 0]])
    with pytest.raises(ValueError, match=r"\(K, 7\)"):
        ops.roi_pool_indices(pts, torch.zeros(2, 1, 7), 4)
    with pytest.raises(ValueError, match="same B"):
        ops.roi_pool_indices(xyz, torch.zeros(3, 1, 7), 4)
    with pytest.raises(ValueError, match=r"\(K, 7\)"):
        ops.roi_pool_indices(pts, torch.zeros(1, 6), 4)
    with pytest.raises(ValueError, match="negative size"):
        ops.roi_pool_indices(pts, torch.tensor([[0.0, 0, 0, -1, 1, 1, 0]]), 4)
    with pytest.raises(ValueError, match="non-finite"):
        ops.roi_pool_indices(pts, torch.tensor([[0.0, 0, math.nan, 1, 1, 1, 0]]), 4)
    with pytest.raises(ValueError, match="float32 or float64"):
        ops.roi_pool_indices(pts, box.long(), 4)
    with pytest.raises(ValueError, match="num_sampled"):
        ops.roi_pool_indices(pts, box, 0)
    for e in (-0.1, math.nan, "x"):
        with pytest.raises(ValueError, match="enlarge"):
            ops.roi_pool_indices(pts, box, 4, enlarge=e)
    for s in (-1, 2**64, 1.5, True):
        with pytest.raises(ValueError, match="seed"):
            ops.roi_pool_indices(pts, box, 4, seed=s)


def test_numpy_and_tensor_counts_accepted():
    xyz = np.random.default_rng(14).uniform(size=(30, 3))
    got = ops.furthest_point_sample(xyz, torch.tensor(5))
    assert isinstance(got, torch.Tensor) and torch.equal(got, ref_fps(torch.from_numpy(xyz), 5))
    assert torch.equal(ops.furthest_point_sample(xyz, np.int64(5)), got)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_tensors_round_trip():
    gen = torch.Generator().manual_seed(15)
    xyz = lidar_like(gen, 2, 4000)
    cuda = xyz.cuda()
    fps = ops.furthest_point_sample(cuda, 256)
    assert fps.is_cuda and torch.equal(fps.cpu(), ops.furthest_point_sample(xyz, 256))
    new_xyz = torch.gather(xyz, 1, fps.cpu()[..., None].expand(-1, -1, 3))
    idx, found = ops.ball_query(cuda, new_xyz.cuda(), 0.8, 16)
    want_idx, want_found = ops.ball_query(xyz, new_xyz, 0.8, 16)
    assert idx.is_cuda and found.is_cuda
    assert torch.equal(idx.cpu(), want_idx) and torch.equal(found.cpu(), want_found)
    dist, nn = ops.three_nn(cuda, new_xyz.cuda())
    want_dist, want_nn = ops.three_nn(xyz, new_xyz)
    assert dist.is_cuda and torch.equal(dist.cpu(), want_dist) and torch.equal(nn.cpu(), want_nn)
    w = ops.three_interpolate_weights(dist)
    assert w.is_cuda
    boxes = torch.tensor([[[5.0, 0, -1, 4, 2, 2, 0.3]] * 3] * 2)
    roi, empty = ops.roi_pool_indices(cuda, boxes.cuda(), 64)
    want_roi, want_empty = ops.roi_pool_indices(xyz, boxes, 64)
    assert roi.is_cuda and torch.equal(roi.cpu(), want_roi) and torch.equal(empty.cpu(), want_empty)
    kept = ops.nms(boxes[0].cuda(), torch.tensor([0.3, 0.2, 0.1]).cuda(), 0.5)
    assert kept.is_cuda and kept.tolist() == [0]
