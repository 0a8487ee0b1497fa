"""rote.aggregate_traversal against a numpy reference (docs/method.md §1).

Reference: each frame's float32 points p (sensor frame) go to the reference
frame as inv(reference_pose) @ pose @ [p; 1]; ego returns (|x| < hx and
|y| < hy in the frame's own sensor frame) are removed first; the range crop
keeps x^2 + y^2 <= max_range^2 in the reference frame; voxel downsampling
replaces the points of each voxel floor((p - min corner) / v) by their
centroid, voxels in first-seen order.
"""

from __future__ import annotations

import numpy as np
import pytest
from _references import ref_transform, ref_voxel  # the numpy reference

import rote

ATOL = 2e-5  # float32 rounding of coordinates up to ~100 m


def _rng(seed):
    return np.random.default_rng(seed)


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_pose(rng, spread=20.0) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = random_rotation(rng)
    m[:3, 3] = rng.uniform(-spread, spread, 3)
    return m


def yaw_pose(yaw, t) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.eye(4)
    m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    m[:3, 3] = t
    return m


def make_frames(seed, F=4, m=400, extent=30.0, with_extra=True):
    rng = _rng(seed)
    frames, poses = [], []
    for i in range(F):
        f = np.column_stack([rng.uniform(-extent, extent, m), rng.uniform(-extent, extent, m), rng.uniform(-2, 3, m)])
        # Plenty of returns in a 3 m box around the sensor (ego returns).
        f[: m // 5, :2] = rng.uniform(-3, 3, (m // 5, 2))
        f = f.astype(np.float32)
        if with_extra and i % 2:
            f = np.concatenate([f, rng.uniform(0, 1, (m, 1)).astype(np.float32)], axis=1)  # intensity
        frames.append(f)
        poses.append(random_pose(rng))
    return frames, np.stack(poses), random_pose(rng)


# ----------------------------------------------------------------- transform


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_transform_matches_reference(seed):
    frames, poses, ref = make_frames(seed)
    got = rote.aggregate_traversal(frames, poses, ref)
    assert got.dtype == np.float32 and got.ndim == 2 and got.shape[1] == 3
    want = ref_transform(frames, poses, ref)
    assert got.shape == want.shape  # nothing dropped, frame order then point order
    np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)


def test_identity_poses_concatenate_frames_unchanged():
    frames, _, _ = make_frames(3, F=3)
    eye = np.stack([np.eye(4)] * 3)
    got = rote.aggregate_traversal(frames, eye, np.eye(4))
    np.testing.assert_array_equal(got, np.concatenate([f[:, :3] for f in frames]))


def test_reference_pose_is_inverted():
    """A frame whose pose equals the reference pose comes back unchanged."""
    rng = _rng(4)
    pose = random_pose(rng)
    f = rng.uniform(-10, 10, (200, 3)).astype(np.float32)
    got = rote.aggregate_traversal([f], pose[None], pose)
    np.testing.assert_allclose(got, f, rtol=0, atol=1e-5)


def test_known_transform():
    # Sensor 10 m along world x, turned 90 degrees left; reference at the world origin.
    pose = yaw_pose(np.pi / 2, [10.0, 0.0, 1.0])
    f = np.float32([[1, 0, 0], [0, 2, 0], [0, 0, 3]])
    got = rote.aggregate_traversal([f], pose[None], np.eye(4))
    np.testing.assert_allclose(got, [[10, 1, 1], [8, 0, 1], [10, 0, 4]], rtol=0, atol=1e-5)


def test_float64_and_layouts_of_frames():
    frames, poses, ref = make_frames(5, with_extra=False)
    want = ref_transform(frames, poses, ref)
    variants = [
        [f.astype(np.float64) for f in frames],
        [np.asfortranarray(f) for f in frames],
        [np.concatenate([f, f], axis=1)[:, 3:] for f in frames],  # non-contiguous slice
    ]
    for v in variants:
        np.testing.assert_allclose(rote.aggregate_traversal(v, poses, ref), want, rtol=0, atol=ATOL)
    # Poses as nested lists and as float32 are converted too.
    np.testing.assert_allclose(rote.aggregate_traversal(frames, poses.tolist(), ref.tolist()), want, rtol=0, atol=ATOL)


def test_empty_frames():
    frames, poses, ref = make_frames(6, F=3)
    frames[1] = np.empty((0, 3), np.float32)
    got = rote.aggregate_traversal(frames, poses, ref)
    np.testing.assert_allclose(got, ref_transform(frames, poses, ref), rtol=0, atol=ATOL)
    none = rote.aggregate_traversal([np.empty((0, 3), np.float32)] * 2, poses[:2], ref)
    assert none.shape == (0, 3) and none.dtype == np.float32
    none = rote.aggregate_traversal([np.empty((0, 3), np.float32)] * 2, poses[:2], ref, voxel_size=0.5)
    assert none.shape == (0, 3) and none.dtype == np.float32


# ----------------------------------------------------------------- ego box


@pytest.mark.parametrize("ego_box", [2.0, (2.0, 2.0), (2.5, 1.0), (0.5, 3.0)])
def test_ego_box_matches_reference(ego_box):
    frames, poses, ref = make_frames(7)
    got = rote.aggregate_traversal(frames, poses, ref, ego_box=ego_box)
    want = ref_transform(frames, poses, ref, ego_box=ego_box)
    assert len(want) < sum(len(f) for f in frames)  # something was removed
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)


def test_ego_box_scalar_means_square():
    frames, poses, ref = make_frames(8)
    np.testing.assert_array_equal(
        rote.aggregate_traversal(frames, poses, ref, ego_box=1.5),
        rote.aggregate_traversal(frames, poses, ref, ego_box=(1.5, 1.5)),
    )


def test_ego_box_is_strict_and_ignores_z():
    f = np.float32([[2, 0, 0], [1.99, 1.99, 5], [-1.5, 0.3, -1], [0, 2, 0], [0, -2.0001, 0], [-2, -1, 0], [0, 0, 100]])
    got = rote.aggregate_traversal([f], np.eye(4)[None], np.eye(4), ego_box=2.0)
    np.testing.assert_array_equal(got, f[[0, 3, 4, 5]])


def test_ego_box_is_in_each_frames_sensor_frame():
    # Frame 0: sensor at world x = 100; frame 1: sensor at the reference origin.
    f = np.float32([[0.5, 0.5, 0], [-100, 0, 0], [5, 5, 0]])
    poses = np.stack([yaw_pose(0.0, [100, 0, 0]), np.eye(4)])
    got = rote.aggregate_traversal([f, f], poses, np.eye(4), ego_box=(2.0, 2.0))
    # Frame 0 loses its own (0.5, 0.5) return (world x = 100.5) but keeps the point
    # at the reference origin; frame 1 loses (0.5, 0.5) too.
    np.testing.assert_allclose(got, [[0, 0, 0], [105, 5, 0], [-100, 0, 0], [5, 5, 0]], rtol=0, atol=1e-5)


# ----------------------------------------------------------------- range crop


@pytest.mark.parametrize("max_range", [5.0, 17.5, 40.0])
def test_max_range_matches_reference(max_range):
    frames, poses, ref = make_frames(9)
    want = ref_transform(frames, poses, ref, max_range=max_range)
    # No reference point is within rounding distance of the boundary (the test is unambiguous).
    ref_all = ref_transform(frames, poses, ref)
    assert (np.abs(np.hypot(ref_all[:, 0], ref_all[:, 1]) - max_range) > 1e-6).all()
    assert 0 < len(want) < len(ref_all)
    got = rote.aggregate_traversal(frames, poses, ref, max_range=max_range)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=0, atol=ATOL)
    assert (np.hypot(got[:, 0].astype(np.float64), got[:, 1]) <= max_range + 1e-4).all()


def test_max_range_boundary_is_inclusive_and_horizontal():
    f = np.float32([[5, 0, 0], [3, 4, 10], [3, 4.0001, 0], [0, 0, 100], [-5.0001, 0, 0], [0, -5, -3]])
    got = rote.aggregate_traversal([f], np.eye(4)[None], np.eye(4), max_range=5.0)
    np.testing.assert_array_equal(got, f[[0, 1, 3, 5]])


def test_max_range_is_around_the_reference_origin():
    ref = yaw_pose(0.0, [50, 0, 0])
    f = np.float32([[50, 0, 0], [51, 1, 0], [0, 0, 0], [60, 0, 0]])  # world frame (identity pose)
    got = rote.aggregate_traversal([f], np.eye(4)[None], ref, max_range=3.0)
    np.testing.assert_allclose(got, [[0, 0, 0], [1, 1, 0]], rtol=0, atol=1e-5)


# ----------------------------------------------------------------- voxels


@pytest.mark.parametrize("voxel", [0.25, 1.0, 3.0])
def test_voxel_downsampling_matches_reference(voxel):
    frames, poses, ref = make_frames(10, m=600, extent=8.0)
    base = rote.aggregate_traversal(frames, poses, ref)
    got = rote.aggregate_traversal(frames, poses, ref, voxel_size=voxel)
    cent, keys, vid = ref_voxel(base, voxel)
    assert len(cent) < len(base)  # voxels do merge points
    assert got.dtype == np.float32 and got.shape == cent.shape
    # Same centroids, in first-seen order.
    np.testing.assert_allclose(got, cent, rtol=0, atol=ATOL)
    # Every output point is the mean of the inputs of its voxel, and lies in it.
    lo = base.astype(np.float64).min(axis=0)
    for v in range(0, len(got), max(1, len(got) // 50)):
        members = base[vid == v].astype(np.float64)
        np.testing.assert_allclose(got[v], members.mean(axis=0), rtol=0, atol=ATOL)
        assert (np.floor((members - lo) / voxel) == keys[v]).all()


def test_voxel_lattice_is_anchored_at_the_min_corner():
    f = np.float32([[0.3, 0.3, 0.3], [0.8, 0.3, 0.3], [1.2, 0.3, 0.3], [1.35, 0.3, 0.3], [0.35, 0.35, 0.35]])
    got = rote.aggregate_traversal([f], np.eye(4)[None], np.eye(4), voxel_size=1.0)
    # Relative to the min corner 0.3: voxels [0.3, 1.3) and [1.3, 2.3); first seen first.
    np.testing.assert_allclose(
        got, [[(0.3 + 0.8 + 1.2 + 0.35) / 4, 0.3125, 0.3125], [1.35, 0.3, 0.3]], rtol=0, atol=1e-6
    )
    # A lattice anchored at 0 would have split them differently: (0.3, 0.8, 0.35) | (1.2, 1.35).
    assert len(got) == 2 and not np.allclose(got[0, 0], (0.3 + 0.8 + 0.35) / 3)


def test_voxel_duplicates_collapse_to_one_point():
    f = np.repeat(np.float32([[1, 2, 3]]), 100, axis=0)
    got = rote.aggregate_traversal([f, f], np.stack([np.eye(4)] * 2), np.eye(4), voxel_size=0.1)
    np.testing.assert_array_equal(got, [[1, 2, 3]])


def test_all_options_together():
    frames, poses, ref = make_frames(11, m=500, extent=12.0)
    base = rote.aggregate_traversal(frames, poses, ref, max_range=15.0, ego_box=(2.0, 1.5))
    want = ref_transform(frames, poses, ref, max_range=15.0, ego_box=(2.0, 1.5))
    np.testing.assert_allclose(base, want, rtol=0, atol=ATOL)
    got = rote.aggregate_traversal(frames, poses, ref, max_range=15.0, ego_box=(2.0, 1.5), voxel_size=0.5)
    cent, _, _ = ref_voxel(base, 0.5)
    np.testing.assert_allclose(got, cent, rtol=0, atol=ATOL)


def test_num_threads_results_identical():
    frames, poses, ref = make_frames(12, F=6)
    outs = [
        rote.aggregate_traversal(frames, poses, ref, ego_box=2.0, max_range=25.0, voxel_size=0.5, num_threads=nt)
        for nt in (1, 2, None)
    ]
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[0], outs[2])


# ----------------------------------------------------------------- errors


def _ok():
    return make_frames(13, F=2, m=50)


@pytest.mark.parametrize("shape", [(2, 3, 4), (3, 4, 4), (1, 4, 4), (4, 4), (2, 16)])
def test_poses_wrong_shape(shape):
    frames, poses, ref = _ok()
    bad = np.zeros(shape)
    with pytest.raises(ValueError, match="poses must have shape"):
        rote.aggregate_traversal(frames, bad, ref)


def _non_rigid():
    scaled = np.eye(4)
    scaled[:3, :3] *= 1.5
    shear = np.eye(4)
    shear[0, 1] = 0.3
    projective = np.eye(4)
    projective[3, 0] = 0.1
    last = np.eye(4)
    last[3, 3] = 2.0
    return {"scaled": scaled, "shear": shear, "projective": projective, "last_row": last}


@pytest.mark.parametrize("kind", sorted(_non_rigid()))
def test_non_rigid_pose(kind):
    frames, poses, ref = _ok()
    bad = poses.copy()
    bad[1] = _non_rigid()[kind]
    with pytest.raises(ValueError, match="rigid|orthonormal"):
        rote.aggregate_traversal(frames, bad, ref)
    with pytest.raises(ValueError, match="rigid|orthonormal"):
        rote.aggregate_traversal(frames, poses, _non_rigid()[kind])


def test_non_finite_poses():
    frames, poses, ref = _ok()
    bad = poses.copy()
    bad[0, 1, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        rote.aggregate_traversal(frames, bad, ref)
    bad_ref = ref.copy()
    bad_ref[0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        rote.aggregate_traversal(frames, poses, bad_ref)


@pytest.mark.parametrize("shape", [(3, 3), (4,), (1, 4, 4)])
def test_reference_pose_wrong_shape(shape):
    frames, poses, _ = _ok()
    with pytest.raises(ValueError, match="reference_pose"):
        rote.aggregate_traversal(frames, poses, np.zeros(shape))


@pytest.mark.parametrize("ego_box", [0.0, -1.0, (1.0, 0.0), (1.0, 2.0, 3.0), float("nan"), (1.0, float("inf"))])
def test_bad_ego_box(ego_box):
    frames, poses, ref = _ok()
    with pytest.raises(ValueError, match="ego_box"):
        rote.aggregate_traversal(frames, poses, ref, ego_box=ego_box)


@pytest.mark.parametrize("value", [0.0, -0.5, float("nan"), float("inf"), "x"])
def test_bad_voxel_size(value):
    frames, poses, ref = _ok()
    with pytest.raises(ValueError, match="voxel_size"):
        rote.aggregate_traversal(frames, poses, ref, voxel_size=value)


@pytest.mark.parametrize("value", [0.0, -5.0, float("nan"), float("inf"), "x"])
def test_bad_max_range(value):
    frames, poses, ref = _ok()
    with pytest.raises(ValueError, match="max_range"):
        rote.aggregate_traversal(frames, poses, ref, max_range=value)


def test_frames_as_single_ndarray():
    _, poses, ref = _ok()
    with pytest.raises(ValueError, match="frames must be a sequence"):
        rote.aggregate_traversal(np.zeros((2, 10, 3), np.float32), poses, ref)


@pytest.mark.parametrize(
    "bad,phrase",
    [
        (np.zeros((5, 2), np.float32), "shape"),
        (np.float32([[0, 0, 0], [np.nan, 1, 1]]), "non-finite"),
        (np.float32([[0, np.inf, 0]]), "non-finite"),
        (np.array([["a", "b", "c"]]), "real numbers"),
    ],
    ids=["n_by_2", "nan", "inf", "strings"],
)
def test_bad_frame(bad, phrase):
    frames, poses, ref = _ok()
    frames[1] = bad
    with pytest.raises(ValueError, match=phrase) as info:
        rote.aggregate_traversal(frames, poses, ref)
    assert "frames[1]" in str(info.value)


@pytest.mark.parametrize("nt", [0, -1, 1.5])
def test_bad_num_threads(nt):
    frames, poses, ref = _ok()
    with pytest.raises(ValueError, match="num_threads"):
        rote.aggregate_traversal(frames, poses, ref, num_threads=nt)


def test_reflection_pose_is_rejected():
    frames = [np.zeros((3, 3), np.float32)]
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="reflection"):
        rote.aggregate_traversal(frames, mirror[None], np.eye(4))
