"""Property-based tests (hypothesis) of rote.geometry.boxes and the box ops of
rote.geometry.ops against the references of tests/_references.py: shapely polygons
for rotated IoU (BEV and 3D), the point-in-box rule written out in numpy,
and a plain greedy NMS loop.

Boxes are drawn with the awkward cases in: zero sizes, duplicates, headings
at multiples of pi/2 and headings a hair apart (near-parallel edges), points
exactly on box faces, boxes far apart (1e6 m) in one call, tied scores and
NMS thresholds equal to an IoU that occurs.

Profiles: tests/conftest.py ("short" in CI, ROTE_HYPOTHESIS=long for 100x).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
pytest.importorskip("shapely")
import torch  # noqa: E402
from _references import (  # noqa: E402
    ref_box_iou,
    ref_inside,  # noqa: E402
    ref_matrix,
    ref_nms,
    ref_points_in_boxes,
    ref_rect_iou,
    ref_roi_pool,
)
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

from rote.geometry import boxes as B  # noqa: E402
from rote.geometry import ops  # noqa: E402


def examples(share: float):
    """`share` of the profile's max_examples (100 short, 10,000 long)."""
    return settings(max_examples=max(1, round(settings.default.max_examples * share)))


# ------------------------------------------------------------------ strategies

HEADINGS = [0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 4, 2 * math.pi]
sizes = st.sampled_from([0.0, 1.0, 2.0, 4.0]) | st.floats(1e-3, 6.0)
headings = st.sampled_from(HEADINGS) | st.floats(-2 * math.pi, 2 * math.pi)
centres = st.sampled_from([0.0, 0.5, 1.0, -1.0, 2.0]) | st.floats(-6.0, 6.0)


@st.composite
def box_sets(draw, min_size=0, max_size=12, spread_far=False):
    """(N, 7) LiDAR boxes near the origin (or, with spread_far, some of them
    1e6 m away in one set), with duplicates and near-parallel pairs."""
    n = draw(st.integers(min_size, max_size))
    rows = []
    for _ in range(n):
        rows.append(
            [
                draw(centres),
                draw(centres),
                draw(st.sampled_from([0.0, 0.5]) | st.floats(-1, 1)),
                draw(sizes),
                draw(sizes),
                draw(sizes),
                draw(headings),
            ]
        )
    b = np.array(rows, dtype=np.float64).reshape(-1, 7)
    if n >= 2 and draw(st.booleans()):
        i, j = draw(st.integers(0, n - 1)), draw(st.integers(0, n - 1))
        how = draw(st.sampled_from(["duplicate", "near_parallel", "turned_pi", "slid"]))
        if how == "duplicate":
            b[j] = b[i]
        elif how == "near_parallel":
            b[j, 6] = b[i, 6] + draw(st.sampled_from([1e-12, -1e-9, 1e-6, 1e-4]))
        elif how == "turned_pi":
            b[j, 3:] = b[i, 3:]
            b[j, 6] += math.pi
        else:  # slid along its own heading: collinear edges
            b[j] = b[i]
            t = draw(st.floats(-1.0, 1.0))
            b[j, 0] += t * math.cos(b[i, 6])
            b[j, 1] += t * math.sin(b[i, 6])
    if spread_far and n:
        far = draw(hnp.arrays(np.bool_, n))
        b[far, 0] += draw(st.sampled_from([1e6, -1e6, 1e4]))
    return b


def rects_of(boxes):
    return np.ascontiguousarray(boxes[:, [0, 1, 3, 4, 6]])


# ------------------------------------------------------------------ IoU


@examples(0.4)
@given(box_sets(max_size=8), box_sets(max_size=8), st.sampled_from([0.0, 1e4, -1e6]))
def test_rotated_iou_2d_matches_shapely(a, b, offset):
    ra, rb = rects_of(a), rects_of(b)
    got = B.rotated_iou_2d(ra, rb)
    assert got.shape == (len(a), len(b)) and got.dtype == np.float64
    np.testing.assert_allclose(got, ref_matrix(ref_rect_iou, ra, rb), rtol=0, atol=1e-9)
    assert ((got >= 0) & (got <= 1)).all()
    np.testing.assert_allclose(B.rotated_iou_2d(rb, ra), got.T, rtol=0, atol=1e-12)
    # Translation invariance, far from the origin (shapely would lose the
    # digits there; the core recentres each pair).
    ra2, rb2 = ra.copy(), rb.copy()
    ra2[:, :2] += offset
    rb2[:, :2] += offset
    np.testing.assert_allclose(B.rotated_iou_2d(ra2, rb2), got, rtol=0, atol=1e-8)


@examples(0.4)
@given(box_sets(max_size=8), box_sets(max_size=8))
def test_iou_bev_and_3d_match_shapely(a, b):
    bev, d3 = B.iou_bev(a, b), B.iou_3d(a, b)
    np.testing.assert_allclose(bev, ref_matrix(ref_box_iou, a, b, False), rtol=0, atol=1e-9)
    np.testing.assert_allclose(d3, ref_matrix(ref_box_iou, a, b, True), rtol=0, atol=1e-9)
    assert ((d3 >= 0) & (d3 <= 1)).all() and ((bev >= 0) & (bev <= 1)).all()
    np.testing.assert_allclose(B.iou_3d(b, a), d3.T, rtol=0, atol=1e-12)
    # Identical boxes of positive size: IoU 1.
    full = (a[:, 3:6] > 0).all(axis=1)
    np.testing.assert_allclose(np.diag(B.iou_3d(a, a))[full], 1.0, rtol=0, atol=1e-12)


# ------------------------------------------------------------------ points in boxes


@st.composite
def points_and_boxes(draw):
    boxes = draw(box_sets(max_size=8))
    offset = np.array([draw(st.sampled_from([0.0, 1e4, -1e6])), draw(st.sampled_from([0.0, 1e4, 1e6])), 0.0])
    n = draw(st.integers(0, 60))
    pts = draw(
        hnp.arrays(
            np.float64, (n, 3), elements=st.sampled_from([0.0, 0.5, 1.0, -1.0, 2.0, -2.0]) | st.floats(-8.0, 8.0)
        )
    )
    # Points on the faces (and corners) of the boxes, in the boxes' own axes.
    face = []
    for x, y, z, dx, dy, dz, h in boxes:
        c, s = math.cos(h), math.sin(h)
        for lx, ly, lz in (
            (dx / 2, 0, 0),
            (0, -dy / 2, 0),
            (0, 0, dz / 2),
            (0, 0, -dz / 2),
            (dx / 2, dy / 2, 0),
            (draw(st.floats(-1, 1)) * dx / 2, draw(st.floats(-1, 1)) * dy / 2, 0.0),
        ):
            face.append([x + c * lx - s * ly, y + s * lx + c * ly, z + lz])
    pts = np.concatenate([pts, np.array(face).reshape(-1, 3)])
    boxes = boxes.copy()
    boxes[:, :3] += offset
    # float32 points: the box centres at the offset must be float32-exact for
    # the on-face points to stay on the faces (offsets 1e4, 1e6 are).
    pts32 = (pts + offset).astype(np.float32)
    return pts32, boxes


@examples(0.5)
@given(points_and_boxes())
def test_points_in_boxes_and_box_point_indices(setup):
    pts, boxes = setup
    inside = ref_points_in_boxes(pts, boxes)
    first = np.where(inside.any(axis=1), inside.argmax(axis=1), -1) if len(boxes) else np.full(len(pts), -1)
    got = B.points_in_boxes(pts, boxes)
    assert got.dtype == np.int32 and got.shape == (len(pts),)
    np.testing.assert_array_equal(got, first)
    lists = B.box_point_indices(pts, boxes)
    assert len(lists) == len(boxes)
    for k in range(len(boxes)):
        np.testing.assert_array_equal(lists[k], np.flatnonzero(inside[:, k]))


@examples(0.3)
@given(points_and_boxes(), st.integers(1, 9), st.sampled_from([0.0, 0.5, 1.0]) | st.floats(0.0, 2.0))
def test_roi_pool_indices_matches_reference(setup, num_sampled, enlarge):
    pts, boxes = setup
    if len(pts) == 0:  # rote.geometry.ops refuses empty clouds, by name
        with pytest.raises(ValueError, match="points is empty"):
            ops.roi_pool_indices(torch.from_numpy(pts), torch.from_numpy(boxes), num_sampled)
        return
    idx, empty = ops.roi_pool_indices(torch.from_numpy(pts), torch.from_numpy(boxes), num_sampled, enlarge=enlarge)
    want_idx, want_empty = ref_roi_pool(pts, boxes, num_sampled, enlarge)
    np.testing.assert_array_equal(idx.numpy(), want_idx)
    np.testing.assert_array_equal(empty.numpy(), want_empty)
    # With a seed: a sorted subset of the points inside, of the right size.
    ridx, rempty = ops.roi_pool_indices(
        torch.from_numpy(pts), torch.from_numpy(boxes), num_sampled, enlarge=enlarge, seed=7
    )
    np.testing.assert_array_equal(rempty.numpy(), want_empty)
    for k, box in enumerate(boxes):
        inside = np.flatnonzero(ref_inside(pts, box, enlarge))
        row = ridx[k].numpy()
        if len(inside) >= num_sampled:
            assert len(np.unique(row)) == num_sampled and (np.diff(row) > 0).all() and np.isin(row, inside).all()
        else:
            np.testing.assert_array_equal(row, want_idx[k])


# ------------------------------------------------------------------ NMS


def greedy_nms(iou, scores, thr):
    """The plain greedy loop: by descending score (ties: lower index first),
    keep a box unless its IoU with a kept box exceeds thr."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    keep = []
    for i in order:
        if all(not iou[k, i] > thr for k in keep):
            keep.append(i)
    return keep


scores_strategy = st.sampled_from([0.5, 0.9, 0.1]) | st.floats(0.0, 1.0)


@examples(0.5)
@given(box_sets(max_size=14, spread_far=True), st.data(), st.sampled_from(["bev", "3d"]))
def test_nms_matches_greedy_loop(boxes, data, mode):
    n = len(boxes)
    scores = data.draw(hnp.arrays(np.float64, n, elements=scores_strategy))
    iou = B.iou_3d(boxes, boxes) if mode == "3d" else B.iou_bev(boxes, boxes)
    occurring = sorted(set(iou[iou > 0].tolist()))
    thr_choices = st.sampled_from([0.0, 0.1, 0.5, 1.0])
    if occurring:  # a threshold equal to an IoU that occurs: the tie must keep the box (">", not ">=")
        thr_choices = thr_choices | st.sampled_from(occurring)
    thr = data.draw(thr_choices)
    got = B.nms(boxes, scores, thr, mode=mode)
    assert got.dtype == np.int64
    want = greedy_nms(iou, scores, thr)
    assert got.tolist() == want
    for k in (0, 1, len(want) // 2, len(want), len(want) + 3):
        assert B.nms(boxes, scores, thr, mode=mode, max_keep=k).tolist() == want[:k]
    # The same against shapely's IoU, where no IoU sits within rounding of
    # the threshold (there the result depends on the last bits of the IoU,
    # which the contract does not fix) and the boxes are near the origin.
    if (np.abs(boxes[:, :2]) < 100).all() and not (np.abs(iou - thr) < 1e-9).any():
        assert got.tolist() == ref_nms(boxes, scores, thr, mode == "3d")
    # rote.geometry.ops.nms: the same on tensors (float32 boxes, BEV).
    if mode == "bev":
        b32 = torch.from_numpy(boxes).float()
        want32 = B.nms(b32.double().numpy(), scores, thr, mode="bev")
        np.testing.assert_array_equal(ops.nms(b32, torch.from_numpy(scores), thr).numpy(), want32)


# ------------------------------------------------------------------ NaN and inf refused


@examples(0.2)
@given(points_and_boxes(), st.sampled_from([np.nan, np.inf, -np.inf]), st.data())
def test_non_finite_inputs_are_refused(setup, bad, data):
    pts, boxes = setup
    if len(boxes) == 0:
        boxes = np.array([[0, 0, 0, 1, 1, 1, 0.0]])
    broken = boxes.copy()
    row = data.draw(st.integers(0, len(boxes) - 1))
    broken[row, data.draw(st.sampled_from([0, 1, 3, 4, 6]))] = bad  # a column the rectangles have too
    if data.draw(st.booleans()):
        broken[row, data.draw(st.sampled_from([2, 5]))] = bad
    bad_pts = np.concatenate([pts, np.zeros((1, 3), np.float32)])
    bad_pts[data.draw(st.integers(0, len(bad_pts) - 1)), data.draw(st.integers(0, 2))] = bad
    scores = np.linspace(0, 1, len(boxes))
    bad_scores = scores.copy()
    bad_scores[data.draw(st.integers(0, len(boxes) - 1))] = bad
    calls = [
        lambda: B.points_in_boxes(pts, broken),
        lambda: B.points_in_boxes(bad_pts, boxes),
        lambda: B.box_point_indices(pts, broken),
        lambda: B.box_point_indices(bad_pts, boxes),
        lambda: B.iou_bev(broken, boxes),
        lambda: B.iou_3d(boxes, broken),
        lambda: B.rotated_iou_2d(rects_of(broken), rects_of(boxes)),
        lambda: B.nms(broken, scores, 0.5),
        lambda: B.nms(boxes, bad_scores, 0.5),
        lambda: ops.nms(torch.from_numpy(broken), torch.from_numpy(scores), 0.5),
        lambda: ops.roi_pool_indices(torch.from_numpy(bad_pts), torch.from_numpy(boxes), 4),
        lambda: ops.roi_pool_indices(torch.from_numpy(pts), torch.from_numpy(broken), 4),
    ]
    for k, call in enumerate(calls):
        if k == 11 and len(pts) == 0:
            continue  # (an empty cloud is refused first, for its emptiness)
        with pytest.raises(ValueError, match="non-finite"):
            call()
