"""rote.geometry.boxes against public values (mmcv, mmdetection3d), shapely polygons and
brute-force point tests, on random and adversarial inputs."""

import math

import numpy as np
import pytest

shapely = pytest.importorskip("shapely")

from _references import ref_box_iou, ref_matrix, ref_nms, ref_points_in_boxes, ref_rect_iou  # noqa: E402

from rote.geometry import boxes as B  # noqa: E402

# ------------------------------------------------------------------ helpers


def random_rects(rng, n, spread=6.0):
    return np.column_stack(
        [
            rng.uniform(-spread, spread, (n, 2)),
            rng.uniform(0.2, 5.0, (n, 2)),
            rng.uniform(-2 * np.pi, 2 * np.pi, n),
        ]
    )


def random_lidar_boxes(rng, n, spread=6.0):
    return np.column_stack(
        [
            rng.uniform(-spread, spread, (n, 2)),
            rng.uniform(-1.0, 1.0, n),
            rng.uniform(0.3, 5.0, (n, 3)),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )


# ------------------------------------------------------------ public values


def test_rotated_iou_2d_mmcv_values():
    a = [[1, 1, 3, 4, 0.5], [2, 2, 3, 4, 0.6], [7, 7, 8, 8, 0.4]]
    b = [[0, 2, 2, 5, 0.3], [2, 1, 3, 3, 0.5], [5, 5, 6, 7, 0.4]]
    expected = [[0.3708, 0.4351, 0.0], [0.1104, 0.4487, 0.0424], [0.0, 0.0, 0.3622]]
    got = B.rotated_iou_2d(a, b)
    assert got.dtype == np.float64 and got.shape == (3, 3)
    np.testing.assert_allclose(got, expected, atol=1e-4)


def _bottom_to_centre(rows):
    arr = np.array(rows, dtype=np.float64)
    arr[:, 2] += arr[:, 5] / 2
    return arr


def test_iou_3d_mmdet3d_values():
    a = _bottom_to_centre(
        [[1.8, -2.5, -1.8, 1.75, 3.39, 1.65, -1.6615927], [8.9, -2.5, -1.6, 1.54, 4.01, 1.57, -1.5215927]]
    )
    b = _bottom_to_centre([[1.2, -3.0, -1.9, 1.8, 3.4, 1.7, -1.9], [8.1, -2.9, -1.8, 1.5, 4.1, 1.6, -1.8]])
    got = B.iou_3d(a, b)
    assert got[0, 0] == pytest.approx(0.3710, abs=1e-4)
    assert got[1, 1] == pytest.approx(0.3322, abs=1e-4)
    assert got[0, 1] == 0.0 and got[1, 0] == 0.0
    np.testing.assert_allclose(np.diag(B.iou_3d(a, a)), [1.0, 1.0], atol=1e-12)


# ------------------------------------------------------- against shapely


def test_rotated_iou_random_matches_shapely():
    rng = np.random.default_rng(0)
    a, b = random_rects(rng, 60), random_rects(rng, 50)
    got = B.rotated_iou_2d(a, b)
    ref = ref_matrix(ref_rect_iou, a, b)
    assert (ref > 0).mean() > 0.1  # the test exercises real overlaps
    np.testing.assert_allclose(got, ref, atol=1e-10)


@pytest.mark.parametrize("three_d", [False, True])
def test_lidar_iou_random_matches_shapely(three_d):
    rng = np.random.default_rng(1)
    a, b = random_lidar_boxes(rng, 40), random_lidar_boxes(rng, 45)
    got = B.iou_3d(a, b) if three_d else B.iou_bev(a, b)
    ref = ref_matrix(ref_box_iou, a, b, three_d)
    assert got.shape == (40, 45) and (ref > 0).any()
    np.testing.assert_allclose(got, ref, atol=1e-10)


@pytest.mark.parametrize("yaw", np.linspace(-2 * np.pi, 2 * np.pi, 37))
def test_identical_boxes_any_yaw(yaw):
    r = [3.3, -7.1, 4.2, 1.7, yaw]
    assert B.rotated_iou_2d([r], [r])[0, 0] == pytest.approx(1.0, abs=1e-12)
    # rotated by pi: the same rectangle
    r_pi = [3.3, -7.1, 4.2, 1.7, yaw + np.pi]
    assert B.rotated_iou_2d([r], [r_pi])[0, 0] == pytest.approx(1.0, abs=1e-12)
    # a square rotated by pi/2 is itself too
    sq, sq90 = [1.0, 2.0, 2.5, 2.5, yaw], [1.0, 2.0, 2.5, 2.5, yaw + np.pi / 2]
    assert B.rotated_iou_2d([sq], [sq90])[0, 0] == pytest.approx(1.0, abs=1e-12)
    box = [10.0, -4.0, -0.5, 4.2, 1.8, 1.6, yaw]
    assert B.iou_3d([box], [box])[0, 0] == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("yaw", [0.0, 0.3, np.pi / 4, 1.0, np.pi / 2, 2.5])
def test_edge_and_corner_touching_is_zero(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    w, h = 4.0, 2.0
    a = [0.0, 0.0, w, h, yaw]
    side = [w * c, w * s, w, h, yaw]  # shares the full right edge
    corner = [w * c - h * s, w * s + h * c, w, h, yaw]  # shares one corner
    got = B.rotated_iou_2d([a], [side, corner])[0]
    assert got[0] == pytest.approx(0.0, abs=1e-12)
    assert got[1] == pytest.approx(0.0, abs=1e-12)
    # half a box of overlap along the edge direction
    half = [w / 2 * c, w / 2 * s, w, h, yaw]
    assert B.rotated_iou_2d([a], [half])[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_nested_boxes():
    outer = [2.0, 1.0, 6.0, 4.0, 0.7]
    inner = [2.3, 1.1, 2.0, 1.0, 0.7 + 0.2]
    got = B.rotated_iou_2d([outer], [inner])[0, 0]
    assert got == pytest.approx(2.0 / 24.0, abs=1e-12)
    assert B.rotated_iou_2d([inner], [outer])[0, 0] == pytest.approx(got, abs=1e-15)
    # inner sharing one side with the outer one
    shared = [2.0 + (3.0 - 1.0) * math.cos(0.7), 1.0 + (3.0 - 1.0) * math.sin(0.7), 2.0, 4.0, 0.7]
    assert B.rotated_iou_2d([outer], [shared])[0, 0] == pytest.approx(8.0 / 24.0, abs=1e-12)


def test_near_parallel_edges_match_shapely():
    rng = np.random.default_rng(2)
    a, b = [], []
    for _ in range(200):
        yaw = rng.uniform(-np.pi, np.pi)
        eps = 10.0 ** rng.uniform(-12, -3) * rng.choice([-1, 1])
        w, h = rng.uniform(1, 5, 2)
        shift = rng.uniform(-1, 1, 2) * [w, h]
        a.append([0.0, 0.0, w, h, yaw])
        b.append([shift[0], shift[1], w * rng.uniform(0.5, 1.5), h, yaw + eps])
    got = np.diag(B.rotated_iou_2d(a, b))
    ref = np.array([ref_rect_iou(x, y) for x, y in zip(a, b)])
    np.testing.assert_allclose(got, ref, atol=1e-9)
    # exactly parallel, collinear edges: one box slid along the other
    got = B.rotated_iou_2d([[0, 0, 4, 2, 0.4]], [[1.0 * math.cos(0.4), 1.0 * math.sin(0.4), 4, 2, 0.4]])[0, 0]
    assert got == pytest.approx(3 / 5, abs=1e-12)


def test_far_from_origin_keeps_precision():
    rng = np.random.default_rng(3)
    a, b = random_rects(rng, 40, spread=3.0), random_rects(rng, 40, spread=3.0)
    near = B.rotated_iou_2d(a, b)
    for offset in (1e4, -3.7e4, 1e6):
        a2, b2 = a.copy(), b.copy()
        a2[:, :2] += offset
        b2[:, :2] += offset
        np.testing.assert_allclose(B.rotated_iou_2d(a2, b2), near, atol=1e-9)
    ref = ref_matrix(ref_rect_iou, a, b)
    np.testing.assert_allclose(near, ref, atol=1e-10)
    # identical boxes 1e4 m away at an awkward yaw
    r = [1e4 + 0.123, -1e4 + 0.456, 4.5, 1.9, 0.987654321]
    assert B.rotated_iou_2d([r], [r])[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_duplicate_and_degenerate_boxes():
    a = [[0, 0, 0, 2, 0.3], [0, 0, 2, 0, 0.3], [0, 0, 0, 0, 0.0], [0, 0, 2, 2, 0.3]]
    got = B.rotated_iou_2d(a, a)
    expected = np.zeros((4, 4))
    expected[3, 3] = 1.0
    np.testing.assert_allclose(got, expected, atol=1e-12)
    flat = [[0, 0, 0, 2, 2, 0, 0.3], [0, 0, 0, 2, 2, 1, 0.3]]
    np.testing.assert_allclose(B.iou_3d(flat, flat), [[0, 0], [0, 1]], atol=1e-12)
    np.testing.assert_allclose(B.iou_bev(flat, flat), [[1, 1], [1, 1]], atol=1e-12)


def test_iou_values_are_clamped():
    rng = np.random.default_rng(4)
    a = random_lidar_boxes(rng, 300, spread=2.0)
    for m in (B.iou_bev(a, a), B.iou_3d(a, a), B.rotated_iou_2d(a[:, [0, 1, 3, 4, 6]], a[:, [0, 1, 3, 4, 6]])):
        assert (m >= 0).all() and (m <= 1).all()
        np.testing.assert_allclose(m, m.T, atol=1e-12)
        np.testing.assert_allclose(np.diag(m), 1.0, atol=1e-12)


def test_empty_and_bad_input():
    assert B.rotated_iou_2d(np.zeros((0, 5)), [[0, 0, 1, 1, 0]]).shape == (0, 1)
    assert B.iou_bev([], np.zeros((3, 7))).shape == (0, 3)
    with pytest.raises(ValueError, match="non-finite"):
        B.rotated_iou_2d([[0, 0, 1, np.nan, 0]], [[0, 0, 1, 1, 0]])
    with pytest.raises(ValueError, match="non-finite"):
        B.iou_3d([[0, 0, 0, 1, 1, 1, 0]], [[0, 0, np.inf, 1, 1, 1, 0]])
    with pytest.raises(ValueError, match="shape"):
        B.iou_bev(np.zeros((2, 5)), np.zeros((2, 7)))
    with pytest.raises(ValueError, match="negative"):
        B.iou_bev([[0, 0, 0, -1, 1, 1, 0]], np.zeros((1, 7)))
    with pytest.raises(ValueError, match="real numbers"):
        B.rotated_iou_2d([["a", "b", "c", "d", "e"]], np.zeros((1, 5)))


# ------------------------------------------------------------ points in boxes


def test_points_in_boxes_random():
    rng = np.random.default_rng(5)
    boxes = random_lidar_boxes(rng, 30, spread=10.0)
    points = rng.uniform(-12, 12, (20000, 4)).astype(np.float32)
    points[:, 2] = rng.uniform(-3, 3, len(points))
    inside = ref_points_in_boxes(points, boxes)
    first = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
    got = B.points_in_boxes(points, boxes)
    assert got.dtype == np.int32
    assert (inside.sum(axis=1) > 1).any()  # overlapping boxes exercised
    np.testing.assert_array_equal(got, first)
    lists = B.box_point_indices(points, boxes)
    assert len(lists) == len(boxes)
    for k in range(len(boxes)):
        assert lists[k].dtype == np.int64
        np.testing.assert_array_equal(lists[k], np.flatnonzero(inside[:, k]))


def test_points_on_box_faces():
    box = np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.0, 0.0]])
    pts = np.array(
        [
            [3.0, 2.0, 0.5],  # on the +x face: outside (strict)
            [1.0, 3.0, 0.5],  # on the +y face: outside
            [1.0, 2.0, 1.0],  # on the top face: inside (|dz| <= dz/2)
            [1.0, 2.0, 0.0],  # on the bottom face: inside
            [2.999, 2.999, 0.999],
            [1.0, 2.0, 1.0001],
        ],
        dtype=np.float32,
    )
    np.testing.assert_array_equal(B.points_in_boxes(pts, box), [-1, -1, 0, 0, 0, -1])


def test_points_in_boxes_many_boxes_and_far_away():
    rng = np.random.default_rng(6)
    boxes = random_lidar_boxes(rng, 400, spread=50.0)
    boxes[:50, 3:5] *= 8  # a few large boxes spanning many grid cells
    boxes[:, :2] += 5e3
    points = (rng.uniform(-55, 55, (30000, 3)) + [5e3, 5e3, 0]).astype(np.float32)
    points[:, 2] = rng.uniform(-3, 3, len(points))
    inside = ref_points_in_boxes(points, boxes)
    first = np.where(inside.any(axis=1), inside.argmax(axis=1), -1)
    np.testing.assert_array_equal(B.points_in_boxes(points, boxes, num_threads=2), first)


def test_points_in_boxes_edge_cases():
    pts = np.zeros((5, 3), np.float32)
    np.testing.assert_array_equal(B.points_in_boxes(pts, np.zeros((0, 7))), [-1] * 5)
    assert B.box_point_indices(pts, np.zeros((0, 7))) == []
    assert B.points_in_boxes(np.zeros((0, 3)), [[0, 0, 0, 1, 1, 1, 0]]).shape == (0,)
    assert B.box_point_indices(np.zeros((0, 3)), [[0, 0, 0, 1, 1, 1, 0]])[0].size == 0
    # a zero-size box contains nothing
    np.testing.assert_array_equal(B.points_in_boxes(pts, [[0, 0, 0, 0, 1, 1, 0]]), [-1] * 5)
    with pytest.raises(ValueError, match="non-finite"):
        B.points_in_boxes([[np.nan, 0, 0]], [[0, 0, 0, 1, 1, 1, 0]])
    with pytest.raises(ValueError, match="non-finite"):
        B.points_in_boxes(pts, [[0, 0, 0, 1, 1, np.nan, 0]])
    with pytest.raises(ValueError, match="shape"):
        B.points_in_boxes(pts, np.zeros((2, 6)))


# ------------------------------------------------------------------------ NMS


@pytest.mark.parametrize("mode", ["bev", "3d"])
def test_nms_matches_reference(mode):
    rng = np.random.default_rng(7)
    boxes = random_lidar_boxes(rng, 120, spread=8.0)
    scores = rng.uniform(0, 1, 120)
    scores[10:20] = 0.5  # ties
    for thr in (0.0, 0.1, 0.5):
        got = B.nms(boxes, scores, thr, mode=mode)
        assert got.dtype == np.int64
        assert got.tolist() == ref_nms(boxes, scores, thr, mode == "3d")


def test_nms_max_keep_is_a_prefix_of_the_full_result():
    rng = np.random.default_rng(8)
    boxes = random_lidar_boxes(rng, 150, spread=6.0)
    boxes[30:40] = boxes[20]  # duplicates
    scores = rng.uniform(0, 1, 150)
    scores[50:60] = 0.5  # ties
    for mode in ("bev", "3d"):
        for thr in (0.0, 0.3, 0.8):
            full = B.nms(boxes, scores, thr, mode=mode)
            for k in (0, 1, 7, len(full) - 1, len(full), len(full) + 5, np.int64(3)):
                got = B.nms(boxes, scores, thr, mode=mode, max_keep=k)
                assert got.dtype == np.int64 and got.tolist() == full[:k].tolist()
    for bad in (-1, 2.5, True, "3"):
        with pytest.raises(ValueError, match="max_keep"):
            B.nms(boxes, scores, 0.5, max_keep=bad)


def test_nms_edge_cases():
    assert B.nms(np.zeros((0, 7)), [], 0.5).tolist() == []
    box = [0, 0, 0, 4, 2, 1.5, 0.3]
    assert B.nms([box, box], [0.2, 0.9], 0.5).tolist() == [1]
    assert B.nms([box, box], [0.2, 0.9], 1.0).tolist() == [1, 0]
    with pytest.raises(ValueError, match="mode"):
        B.nms([box], [1.0], 0.5, mode="2d")
    with pytest.raises(ValueError, match="scores"):
        B.nms([box], [1.0, 2.0], 0.5)
    with pytest.raises(ValueError, match="iou_threshold"):
        B.nms([box], [1.0], 1.5)
    with pytest.raises(ValueError, match="non-finite"):
        B.nms([box], [np.nan], 0.5)
