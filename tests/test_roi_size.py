"""Stage two's size learning (RoI scaling, the extent histogram, no size loss
for boxes the camera crop cuts) and the size diagnostic (`rote diagnose size`),
each against a plain reference."""

import math

import numpy as np
import pytest
import torch
from test_models import tiny_config

from rote.apps.cli import main
from rote.apps.diagnose import _stretched, collect_sizes, format_size_table, summarize_sizes
from rote.data import KittiDataset
from rote.geometry.boxes import box_corners, points_in_boxes
from rote.models import PointRCNN, load_config
from rote.models.roi_head import canonical_targets, extent_histogram, random_axis_scales
from rote.training import DetectionDataset
from rote.training.data import boxes_in_view, front_view_mask


def extent_histogram_reference(local, scores, bins):
    """One RoI, one point at a time."""
    out = []
    for r in range(local.shape[0]):
        row = []
        w = [max(float(s), 0.0) for s in scores[r]]
        total = sum(w)
        for axis, (lo, hi, n) in enumerate(bins):
            h = [0.0] * int(n)
            for p, wp in zip(local[r], w):
                k = math.floor((float(p[axis]) - lo) / (hi - lo) * n)
                h[min(max(k, 0), int(n) - 1)] += wp
            row += [v / max(total, 1e-6) for v in h]
        row.append(total / local.shape[1])
        out.append(row)
    return torch.tensor(out)


def test_extent_histogram_matches_a_loop():
    g = torch.Generator().manual_seed(0)
    local = torch.randn(5, 40, 3, generator=g) * 2.5  # many beyond the ranges: end bins
    scores = torch.rand(5, 40, generator=g)
    scores[1] = 0.0  # an RoI without foreground
    local[2, :, 0] = 0.25  # exactly on a bin edge
    bins = [[-4.0, 4.0, 32], [-2.0, 2.0, 16], [-2.0, 2.0, 8]]
    got = extent_histogram(local, scores, bins)
    assert got.shape == (5, 57)
    torch.testing.assert_close(got, extent_histogram_reference(local, scores, bins).float(), atol=1e-6, rtol=1e-5)
    assert torch.all(got[1] == 0)
    torch.testing.assert_close(got[0, :32].sum(), torch.tensor(1.0))


def test_random_axis_scales_are_log_uniform_in_their_ranges():
    s = random_axis_scales(20000, [[0.8, 1.25], [0.9, 1.1], [1.0, 1.0]], torch.Generator().manual_seed(1))
    assert s.shape == (20000, 3)
    assert 0.8 <= s[:, 0].min() and s[:, 0].max() <= 1.25
    assert 0.9 <= s[:, 1].min() and s[:, 1].max() <= 1.1
    assert torch.all(s[:, 2] == 1.0)
    # log-uniform: the mean of log s is the middle of the log range
    assert abs(float(s[:, 0].log().mean()) - (math.log(0.8) + math.log(1.25)) / 2) < 0.01


def test_scaled_targets_hold_the_scaled_points():
    """Points inside a box, moved to the RoI's frame and scaled per axis,
    lie inside the scaled canonical target box, and only those."""
    rng = np.random.default_rng(2)
    gt = torch.tensor([[10.0, 5.0, -1.0, 4.5, 1.9, 1.6, 0.7]], dtype=torch.float64)
    roi = torch.tensor([[10.3, 4.8, -0.9, 3.9, 1.6, 1.5, 0.75]], dtype=torch.float64)
    scales = torch.tensor([[1.2, 0.9, 1.05]], dtype=torch.float64)
    pts = torch.from_numpy(rng.uniform([6, 1, -2.5], [14, 9, 0.5], (4000, 3)))
    inside = points_in_boxes(pts.numpy(), gt.numpy()) >= 0
    from rote.models.box_coding import rotate_z

    local = rotate_z((pts - roi[0, :3])[None], -roi[:, 6])[0] * scales[0]
    box, scaled_roi = canonical_targets(gt, roi, scales)
    assert torch.allclose(scaled_roi[0, 3:6], roi[0, 3:6] * scales[0])
    assert torch.all(scaled_roi[0, [0, 1, 2, 6]] == 0)
    inside_scaled = points_in_boxes(local.numpy(), box.numpy()) >= 0
    # a per-axis scale of a slightly rotated box is a box up to the residual
    # heading (0.05 rad): compare away from its faces
    assert (inside == inside_scaled).mean() > 0.99
    assert abs(float(box[0, 3]) - 4.5 * 1.2) < 1e-9 and abs(float(box[0, 4]) - 1.9 * 0.9) < 1e-9


def test_flipped_heading_is_folded():
    gt = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, math.pi]], dtype=torch.float64)
    roi = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.1]], dtype=torch.float64)
    box, _ = canonical_targets(gt, roi)
    assert abs(float(box[0, 6]) - (-0.1)) < 1e-9


def _roi_losses(model, scales, size_weight):
    torch.manual_seed(0)
    head = model.roi_head
    n = 6
    codes = torch.zeros(n, 7, requires_grad=True)
    rois = torch.tensor([[5.0 + i, 1.0, -1.0, 3.9, 1.6, 1.5, 0.1 * i] for i in range(n)])
    matched = rois.clone()
    matched[:, 3] += 0.6
    iou = torch.full((n,), 0.8)
    anchors = head.size_anchors(rois, torch.ones(n, dtype=torch.long))
    losses = head.loss(torch.zeros(n), codes, rois, matched, iou, anchors, scales, size_weight)
    (losses["rcnn_box"] + losses["rcnn_corner"]).backward()
    return losses, codes.grad


def test_boxes_without_a_reliable_size_give_no_size_gradient():
    model = PointRCNN(tiny_config())
    w = torch.tensor([1.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    _, grad = _roi_losses(model, None, w)
    assert torch.all(grad[w == 0, 3:6] == 0)
    assert torch.all(grad[w == 1, 3].abs() > 0)
    # the centre and heading are still trained for every box (the box code loss)
    full, grad_all = _roi_losses(model, None, None)
    assert torch.all(grad_all[:, 3].abs() > 0)
    none, _ = _roi_losses(model, None, torch.zeros(6))
    assert float(none["rcnn_corner"].detach()) == 0.0
    assert float(none["rcnn_box"].detach()) < float(full["rcnn_box"].detach())


def test_unit_scales_change_nothing():
    model = PointRCNN(tiny_config())
    a, _ = _roi_losses(model, None, None)
    b, _ = _roi_losses(model, torch.ones(6, 3), None)
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    c, _ = _roi_losses(model, torch.full((6, 3), 1.2), None)
    assert not torch.isclose(a["rcnn_box"], c["rcnn_box"])


def test_configs_validate_the_size_learning_keys():
    for name in ("small", "paper"):
        rh = load_config(name)["model"]["roi_head"]
        assert len(rh["size_augment"]) == 3 and len(rh["extent_bins"]) == 3
    cfg = tiny_config()
    cfg["model"]["roi_head"]["size_augment"] = [[1.2, 0.8], [1, 1], [1, 1]]
    with pytest.raises(ValueError, match="size_augment"):
        load_config(cfg)
    cfg = tiny_config()
    cfg["model"]["roi_head"]["extent_bins"] = [[-4, 4, 0], [-2, 2, 8], [-2, 2, 8]]
    with pytest.raises(ValueError, match="extent_bins"):
        load_config(cfg)
    cfg = tiny_config()
    cfg["model"]["roi_head"].update(size_augment=[], extent_bins=[])
    model = PointRCNN(cfg)  # both off: the head of before
    assert model.roi_head.extent_fc is None and model.roi_head.training_scales(4) is None


def test_training_step_runs_with_size_learning_on_and_off():
    from test_models import scene

    for on in (True, False):
        cfg = tiny_config()
        if not on:
            cfg["model"]["roi_head"].update(size_augment=[], extent_bins=[])
        model = PointRCNN(cfg).train()
        batch = scene()
        batch["gt_size_weight"] = torch.ones(batch["gt_boxes"].shape[:2])
        batch["gt_size_weight"][0, 0] = 0.0
        losses = model(batch)
        losses["loss"].backward()
        assert torch.isfinite(losses["loss"])


@pytest.fixture(scope="module")
def world(kitti_world):
    return kitti_world  # read-only, shared (tests/conftest.py)


def test_boxes_in_view_against_the_corner_points(world):
    ds = KittiDataset(world, "trainval")
    seen_cut = seen_whole = 0
    for fid in ds.frame_ids[:10]:
        boxes, _ = ds.boxes(fid)
        calib = ds.calib(fid)
        got = boxes_in_view(boxes, calib)
        for b, g in zip(boxes, got):
            c = box_corners(b[None])[0]
            mid = (c[:4] + c[4:]) / 2
            assert g == bool(front_view_mask(mid, calib).all())
        seen_cut += int((~got).sum())
        seen_whole += int(got.sum())
    assert seen_cut and seen_whole  # both kinds occur in the world


def test_samples_carry_size_weights(world):
    cfg = tiny_config()
    data = DetectionDataset(world, cfg, split="train", train=True)
    s = data[0]
    assert s["gt_size_weight"].shape == (len(s["gt_boxes"]),)
    assert set(np.unique(s["gt_size_weight"])) <= {0.0, 1.0}


def test_stretch_moves_only_the_points_of_each_box():
    rng = np.random.default_rng(3)
    pts = torch.from_numpy(rng.uniform([-10, -10, -2], [10, 10, 1], (3000, 3)).astype(np.float32))
    boxes = np.array([[0.0, 0.0, -0.5, 4.0, 2.0, 2.0, 0.6], [6.0, 6.0, -0.5, 1.0, 1.0, 2.0, 0.0]])
    out = _stretched(pts, boxes, 1.2)
    owner = points_in_boxes(pts.numpy().astype(np.float64), boxes)
    moved = (out - pts).abs().sum(dim=1) > 0
    assert not moved[torch.from_numpy(owner < 0)].any()
    for k, b in enumerate(boxes):
        sel = owner == k
        c, s = math.cos(b[6]), math.sin(b[6])
        d0 = pts[sel, :2].double() - torch.tensor(b[:2])
        d1 = out[sel, :2].double() - torch.tensor(b[:2])
        u, v = torch.tensor([c, s], dtype=torch.float64), torch.tensor([-s, c], dtype=torch.float64)
        along0, along1, across0, across1 = d0 @ u, d1 @ u, d0 @ v, d1 @ v
        torch.testing.assert_close(along1, along0 * 1.2, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(across1, across0, atol=1e-5, rtol=1e-5)
    assert torch.equal(out[:, 2], pts[:, 2])


def test_summary_statistics_against_numpy():
    rng = np.random.default_rng(4)
    n = 200
    true = np.column_stack([rng.normal(4.5, 0.4, n), rng.normal(1.9, 0.1, n), np.full(n, 1.6)])
    pred = true + rng.normal(0, 0.1, (n, 3))
    det = pred.copy()
    det[::4] = np.nan  # unmatched
    rows = {
        "cls": np.array(["Car"] * n),
        "depth": rng.uniform(0, 79, n),
        "true": true,
        "gt_roi": pred,
        "detection": det,
        "stretched": pred * [1.1, 1, 1],
    }
    s = summarize_sizes(rows, ["Car", "Cyclist"])
    cell = s["Car"]["0-80"]
    assert cell["n"] == n and s["Cyclist"]["0-80"]["n"] == 0
    assert abs(cell["gt_roi"]["length"]["corr"] - np.corrcoef(true[:, 0], pred[:, 0])[0, 1]) < 1e-12
    assert cell["detection"]["length"]["n"] == n - 50
    assert abs(cell["stretch_ratio"] - 1.1) < 1e-12
    near = rows["depth"] < 15
    assert s["Car"]["0-15"]["n"] == int(near.sum())
    assert abs(s["Car"]["0-15"]["gt_roi"]["width"]["pred_mean"] - pred[near, 1].mean()) < 1e-12
    assert "| Car | 0-80 | 200 |" in format_size_table(s)


def test_diagnose_size_command(world, tmp_path, capsys):
    cfg = tiny_config()
    model = PointRCNN(cfg)
    ckpt = tmp_path / "model.pt"
    torch.save(model.checkpoint(), ckpt)
    rows = collect_sizes(model, world, split="val", progress=False)
    assert len(rows["cls"]) == len(rows["true"]) == len(rows["stretched"]) > 0
    assert np.isfinite(rows["gt_roi"]).all()
    out = tmp_path / "size.json"
    assert main(["diagnose", "size", str(ckpt), str(world), "--split", "val", "--json", str(out), "--no-progress"]) == 0
    assert "stretch" in capsys.readouterr().out and out.is_file()
    assert main(["diagnose", "size", str(tmp_path / "missing.pt"), str(world)]) == 2
