"""rote.models.PVRCNN: configs, anchor assignment against a direct
implementation, train-mode losses and gradients, a loss that falls on one
scene, eval-mode outputs."""

import copy
import math

import numpy as np
import pytest
import torch
from _scenes import toy_scene

from rote.geometry.boxes import iou_bev
from rote.models import PVRCNN, load_pvrcnn_config
from rote.models.pvrcnn import LOSS_KEYS
from rote.models.pvrcnn_anchor import ResidualCoder, assign_class, make_anchors
from rote.models.pvrcnn_parts import bev_interpolate, roi_grid_points, voxel_centres


def tiny_config():
    """`small` shrunk to a 25.6 m x 25.6 m range and slim layers (a 16 x 16 BEV map)."""
    cfg = load_pvrcnn_config("small")
    m = cfg["model"]
    cfg["data"]["point_range"] = [0.0, -12.8, -3.0, 25.6, 12.8, 1.0]
    m["voxel"]["max_voxels"] = {"train": 4000, "test": 4000}
    m["backbone_3d"] = {"channels": [8, 8, 16, 16, 16], "out_channels": 16}
    m["backbone_2d"].update(layer_nums=[1, 1], num_filters=[16, 32], num_upsample_filters=[16, 16])
    m["vsa"]["num_keypoints"] = 128
    m["vsa"]["out_channels"] = 32
    for layer in m["vsa"]["layers"].values():
        layer["mlps"] = [[8], [8]]
        layer["nsamples"] = [8, 8]
    m["point_head"]["cls_fc"] = [16]
    m["proposal"]["train"].update(nms_pre=256, nms_post=32)
    m["proposal"]["test"].update(nms_pre=256, nms_post=16)
    rh = m["roi_head"]
    rh.update(grid_size=3, mlps=[[8], [8]], nsamples=[8, 8], shared_fc=[32], cls_fc=[32], reg_fc=[32])
    rh["sampler"]["roi_per_image"] = 16
    return cfg


def scene(batch=2, n=720, seed=0):
    """Ground clutter plus two cars and a pedestrian made of points (B, n, 3)."""
    return toy_scene(
        [
            [10.0, 2.0, -0.9, 3.9, 1.6, 1.5, 0.4, 1],
            [18.0, -6.0, -0.9, 4.2, 1.7, 1.6, -1.2, 1],
            [6.0, -3.0, -0.8, 0.8, 0.6, 1.7, 0.0, 2],
        ],
        [25.0, 25.0, 0.2],
        [0.0, -12.5, -1.7],
        batch,
        n,
        seed,
    )


# --------------------------------------------------------------------------- configs


def test_paper_config_builds_openpcdet_sized_model():
    cfg = load_pvrcnn_config("paper")
    assert cfg["model"]["voxel"]["size"] == [0.05, 0.05, 0.1]
    assert cfg["model"]["vsa"]["num_keypoints"] == 2048
    model = PVRCNN("paper")
    assert model.grid_shape == (41, 1600, 1408)
    assert tuple(model.anchor_head.anchors.shape) == (200, 176, 6, 7)
    n = sum(p.numel() for p in model.parameters())
    assert 12.5e6 < n < 13.7e6  # OpenPCDet's PV-RCNN has about 13.1 M parameters


def test_small_config_is_smaller():
    assert sum(p.numel() for p in PVRCNN("small").parameters()) < 3e6


def test_config_errors(tmp_path):
    cfg = load_pvrcnn_config("small")
    bad = copy.deepcopy(cfg)
    bad["model"]["roi_head"]["grid_sise"] = 6
    with pytest.raises(ValueError, match="unknown key model.roi_head.grid_sise"):
        PVRCNN(bad)
    bad = copy.deepcopy(cfg)
    del bad["model"]["vsa"]["num_keypoints"]
    with pytest.raises(ValueError, match="missing key model.vsa.num_keypoints"):
        load_pvrcnn_config(bad)
    bad = copy.deepcopy(cfg)
    bad["model"]["anchor_head"]["dir_offset"] = "pi/4"
    with pytest.raises(ValueError, match="dir_offset must be a number"):
        load_pvrcnn_config(bad)
    bad = copy.deepcopy(cfg)
    bad["model"]["classes"] = ["Car", "Truck"]
    with pytest.raises(ValueError, match="no anchor for class 'Truck'"):
        PVRCNN(bad)
    bad = copy.deepcopy(cfg)
    bad["data"]["point_range"] = [0.0, -25.6, -0.5, 51.2, 25.6, 0.5]  # 10 voxels along z
    with pytest.raises(ValueError, match="too small for 8x"):
        PVRCNN(bad)
    bad = copy.deepcopy(cfg)
    bad["data"]["point_range"] = [0.0, -25.6, -3.0, 49.6, 25.6, 1.0]  # a 31-wide BEV map: the blocks disagree
    with pytest.raises(ValueError, match="upsample to different sizes"):
        PVRCNN(bad)
    path = tmp_path / "c.yaml"
    path.write_text("model: [1, 2]\ndata: {}\ntrain: {}\n")
    with pytest.raises(ValueError, match="model must be a mapping"):
        load_pvrcnn_config(str(path))
    with pytest.raises(ValueError, match="unknown config"):
        load_pvrcnn_config("medium")


def test_bad_inputs():
    model = PVRCNN(tiny_config())
    with pytest.raises(ValueError, match="points must be"):
        model({"points": torch.zeros(2, 10, 4)})
    with pytest.raises(ValueError, match="gt_boxes"):
        model({"points": torch.zeros(2, 10, 3)})


# --------------------------------------------------------------------------- anchors


def slow_assign(anchors, gt, matched, unmatched):
    """Direct per-anchor statement of the assignment rule."""
    n, g = len(anchors), len(gt)
    if g == 0:
        return np.zeros(n, np.int64), np.full(n, -1, np.int64)
    iou = np.array([[iou_bev(anchors[i : i + 1], gt[j : j + 1])[0, 0] for j in range(g)] for i in range(n)])
    labels, index = np.full(n, -1, np.int64), np.full(n, -1, np.int64)
    for i in range(n):
        best = int(np.argmax(iou[i]))
        forced = any(iou[i, j] > 0 and iou[i, j] == iou[:, j].max() for j in range(g))
        if iou[i, best] >= matched or forced:
            labels[i], index[i] = 1, best
        elif iou[i, best] < unmatched:
            labels[i] = 0
    return labels, index


def test_anchor_assignment_matches_direct_implementation():
    rng = np.random.default_rng(3)
    anchors = (
        make_anchors(
            [{"size": [3.9, 1.6, 1.56], "bottom": -1.78}], [0.0, 1.57], [0.0, -8.0, -3.0, 16.0, 8.0, 1.0], 9, 9
        )
        .reshape(-1, 7)
        .double()
        .numpy()
    )
    for trial in range(6):
        g = trial % 4
        gt = np.column_stack(
            [
                rng.uniform(0, 16, g),
                rng.uniform(-8, 8, g),
                rng.uniform(-1.5, -0.5, g),
                rng.uniform(1.5, 5, g),
                rng.uniform(1, 2.5, g),
                rng.uniform(1, 2, g),
                rng.uniform(-np.pi, np.pi, g),
            ]
        )
        if trial == 5:  # a box far from every anchor forces none
            gt = np.vstack([gt, [100.0, 100.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
        fast = assign_class(anchors, gt, 0.6, 0.45)
        slow = slow_assign(anchors, gt, 0.6, 0.45)
        np.testing.assert_array_equal(fast[0], slow[0])
        np.testing.assert_array_equal(fast[1], slow[1])
        if g:
            assert (fast[0] == 1).sum() >= 1


def test_head_targets_per_class_match_direct_implementation():
    head = PVRCNN(tiny_config()).anchor_head
    rng = np.random.default_rng(5)
    k = 6
    gt = np.column_stack(
        [
            rng.uniform(0, 25, k),
            rng.uniform(-12, 12, k),
            rng.uniform(-1.5, -0.5, k),
            rng.uniform(0.6, 4.5, k),
            rng.uniform(0.5, 2.0, k),
            rng.uniform(1, 2, k),
            rng.uniform(-np.pi, np.pi, k),
            [1, 1, 2, 3, 3, 0],
        ]
    )  # the last row is padding
    labels, targets, matched = head.assign_targets(torch.tensor(gt[None], dtype=torch.float32))
    anchors = head.anchors.reshape(-1, 7)
    cls_of = head.anchor_class().numpy()
    for c, acfg in enumerate(head.anchor_cfgs):
        sel = np.nonzero(cls_of == c)[0]
        boxes = gt[gt[:, 7] == c + 1, :7].astype(np.float32).astype(np.float64)
        lab, idx = slow_assign(anchors[sel].double().numpy(), boxes, acfg["matched"], acfg["unmatched"])
        np.testing.assert_array_equal(labels[0, sel].numpy(), np.where(lab > 0, c + 1, lab))
        fg = lab > 0
        assert fg.any()
        np.testing.assert_allclose(matched[0, sel[fg]].numpy(), boxes[idx[fg]], atol=1e-5)
        decoded = ResidualCoder.decode(targets[0, sel[fg]], anchors[sel[fg]])
        np.testing.assert_allclose(decoded.numpy(), boxes[idx[fg]], atol=1e-4)
    assert (targets[labels <= 0] == 0).all()


def test_residual_coder_round_trip_and_direction():
    rng = np.random.default_rng(0)
    anchors = torch.tensor(
        np.column_stack([rng.uniform(0, 10, (20, 3)), rng.uniform(0.5, 4, (20, 3)), rng.choice([0.0, 1.57], 20)]),
        dtype=torch.float32,
    )
    boxes = torch.tensor(
        np.column_stack([rng.uniform(0, 10, (20, 3)), rng.uniform(0.5, 4, (20, 3)), rng.uniform(-3, 3, 20)]),
        dtype=torch.float32,
    )
    back = ResidualCoder.decode(ResidualCoder.encode(boxes, anchors), anchors)
    torch.testing.assert_close(back, boxes, atol=1e-4, rtol=1e-4)
    # The direction bin picks the heading among theta and theta + pi.
    model = PVRCNN(tiny_config())
    head = model.anchor_head
    heading = torch.tensor([0.3, 0.3 + math.pi, -2.0, 1.2])
    matched = torch.zeros(4, 7)
    matched[:, 6] = heading
    bins = head._dir_targets(matched)
    n = head.anchors.reshape(-1, 7).shape[0]
    codes = torch.zeros(1, n, 7)
    anchors = head.anchors.reshape(-1, 7)
    for i in range(4):
        codes[0, i, 6] = (heading[i] - anchors[i, 6]) + math.pi  # decode lands on the opposite heading
    logits = torch.zeros(1, n, 2)
    logits[0, :4] = torch.nn.functional.one_hot(bins, 2).float() * 10
    dec = head.decode(codes, logits)[0, :4, 6]
    diff = torch.remainder(dec - heading + math.pi, 2 * math.pi) - math.pi
    assert diff.abs().max() < 1e-4


# --------------------------------------------------------------------------- geometry


def test_bev_interpolation_voxel_centres_and_grid_points():
    rng = [0.0, -4.0, -3.0, 8.0, 4.0, 1.0]
    size = [0.5, 0.5, 0.25]
    h, w = 4, 4  # stride 4: 2 m cells
    yy, xx = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    bev = torch.stack([xx, yy])  # channel 0 = column, channel 1 = row
    centres = torch.tensor([[1.0, -3.0], [3.0, 1.0], [4.0, 2.0], [7.0, 3.0]])  # cell centres, a midpoint, a corner
    out = bev_interpolate(bev, centres, 4, size, rng)
    torch.testing.assert_close(out, torch.tensor([[0.0, 0.0], [1.0, 2.0], [1.5, 2.5], [3.0, 3.0]]))
    idx = torch.tensor([[0, 0, 0, 0], [0, 3, 2, 1]], dtype=torch.int32)  # (batch, z, y, x)
    torch.testing.assert_close(voxel_centres(idx, 2, size, rng), torch.tensor([[0.5, -3.5, -2.75], [1.5, -1.5, -1.25]]))
    roi = torch.tensor([[5.0, 1.0, 0.0, 4.0, 2.0, 1.0, math.pi / 2]])
    grid = roi_grid_points(roi, 2)[0]
    assert grid.shape == (8, 3)
    # Rotated by 90 degrees: x spans the RoI's width (2 m), y its length (4 m).
    torch.testing.assert_close(grid[:, 0].unique(), torch.tensor([4.5, 5.5]))
    torch.testing.assert_close(grid[:, 1].unique(), torch.tensor([0.0, 2.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(grid[:, 2].unique(), torch.tensor([-0.25, 0.25]))


# --------------------------------------------------------------------------- forward


def test_train_forward_losses_and_gradients():
    torch.manual_seed(0)
    model = PVRCNN(tiny_config()).train()
    batch = scene()
    batch["generator"] = torch.Generator().manual_seed(0)
    losses = model(batch)
    for k in (*LOSS_KEYS, "rpn_fg", "point_fg", "roi_fg"):
        assert k in losses and torch.isfinite(losses[k]), k
    assert losses["rpn_fg"] > 0 and losses["point_fg"] > 0 and losses["roi_fg"] > 0
    torch.testing.assert_close(losses["loss"], sum(losses[k] for k in LOSS_KEYS[:-1]))
    losses["loss"].backward()
    groups = {}
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        groups.setdefault(name.split(".")[0], 0.0)
        groups[name.split(".")[0]] += float(p.grad.abs().sum())
    assert set(groups) == {"backbone_3d", "backbone_2d", "anchor_head", "vsa", "point_head", "roi_head"}
    assert all(v > 0 for v in groups.values()), groups


def test_loss_decreases_on_one_scene():
    torch.manual_seed(0)
    model = PVRCNN(tiny_config()).train()
    batch = scene(batch=1, n=480, seed=1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    history = []
    for step in range(20):
        batch["generator"] = torch.Generator().manual_seed(step)
        losses = model(batch)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        history.append(float(losses["loss"].detach()))
    assert np.mean(history[-4:]) < 0.7 * np.mean(history[:4]), history


def test_eval_outputs():
    torch.manual_seed(0)
    model = PVRCNN(tiny_config()).eval()
    with torch.no_grad():
        out = model(scene())
    assert len(out) == 2
    for det in out:
        d = len(det["boxes"])
        assert det["boxes"].shape == (d, 7) and det["scores"].shape == (d,) and det["labels"].shape == (d,)
        assert torch.isfinite(det["boxes"]).all()
        assert ((det["scores"] >= 0.1) & (det["scores"] <= 1)).all()
        assert ((det["labels"] >= 1) & (det["labels"] <= 3)).all()
        assert (det["boxes"][:, 3:6] > 0).all()
    res = model.results(out)
    assert len(res) == 2 and res[0]["boxes_lidar"].shape == (len(out[0]["boxes"]), 7)
    assert set(res[0]["name"]) <= {"Car", "Pedestrian", "Cyclist"}
    # With a score threshold of 0 every scan returns boxes.
    cfg = tiny_config()
    cfg["model"]["post"]["score_thresh"] = 0.0
    model = PVRCNN(cfg).eval()
    with torch.no_grad():
        out = model(scene())
    assert all(len(d["boxes"]) > 0 for d in out)
    # A scan without points in the range still gets an answer.
    batch = scene()
    batch["points"][1, :, 0] = -5.0
    with torch.no_grad():
        out = model(batch)
    assert len(out) == 2 and out[1]["boxes"].shape[1:] == (7,)
