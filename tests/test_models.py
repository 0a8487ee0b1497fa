"""rote.models: configs, box coding, PointNet++ blocks, PointRCNN forward,
losses, FB-S targets in the point head, checkpoints."""

import copy
import math

import numpy as np
import pytest
import torch
from _scenes import toy_scene

from rote.models import PointRCNN, load_config
from rote.models.box_coding import PointResidualCoder, RoIResidualCoder, box_corners, to_canonical
from rote.models.pointnet2 import FeaturePropagation, SetAbstraction, gather_points


def tiny_config():
    """`small` shrunk further so that a forward/backward takes well under a second."""
    cfg = load_config("small")
    m = cfg["model"]
    m["backbone"]["sa"] = [
        {"npoint": 128, "radii": [1.0, 2.0], "nsamples": [8, 16], "mlps": [[8, 16], [8, 16]]},
        {"npoint": 32, "radii": [2.0, 4.0], "nsamples": [8, 16], "mlps": [[32, 32], [32, 32]]},
    ]
    m["backbone"]["fp"] = [[32], [32]]
    m["point_head"]["cls_fc"] = [32]
    m["point_head"]["reg_fc"] = [32]
    m["proposal"]["train"].update(nms_pre=256, nms_post=32)
    m["proposal"]["test"].update(nms_pre=256, nms_post=16)
    rh = m["roi_head"]
    rh.update(num_points=32, xyz_up=[16])
    rh["sa"] = [
        {"npoint": 8, "radius": 0.6, "nsample": 8, "mlp": [16, 32]},
        {"npoint": None, "radius": 100.0, "nsample": 8, "mlp": [32, 64]},
    ]
    rh["cls_fc"] = [32]
    rh["reg_fc"] = [32]
    rh["sampler"]["roi_per_image"] = 16
    cfg["data"]["num_points"] = 512
    return cfg


def scene(batch=2, n=512, seed=0):
    """Random ground clutter plus two cars and a pedestrian made of points."""
    return toy_scene(
        [
            [12.0, 2.0, -0.9, 3.9, 1.6, 1.5, 0.4, 1],
            [25.0, -6.0, -0.9, 4.2, 1.7, 1.6, -1.2, 1],
            [8.0, -3.0, -0.8, 0.8, 0.6, 1.7, 0.0, 2],
        ],
        [40.0, 30.0, 0.2],
        [0.0, -15.0, -1.7],
        batch,
        n,
        seed,
    )


# --------------------------------------------------------------------------- configs


def test_builtin_configs_load_and_match_schema():
    paper, small = load_config("paper"), load_config("small")
    assert paper["data"]["num_points"] == 16384
    assert [lv["npoint"] for lv in paper["model"]["backbone"]["sa"]] == [4096, 1024, 256, 64]
    assert paper["model"]["proposal"]["train"]["nms_post"] == 512
    assert small["data"]["num_points"] == 4096
    assert small["train"]["lr"] == pytest.approx(1.5e-3) == paper["train"]["lr"]
    assert small["train"]["grad_clip"] == 10


def test_paper_config_builds_openpcdet_sized_model():
    n = sum(p.numel() for p in PointRCNN("paper").parameters())
    assert 3.5e6 < n < 4.5e6  # OpenPCDet's PointRCNN has about 4.0 M parameters


def test_config_errors(tmp_path):
    cfg = load_config("small")
    bad = copy.deepcopy(cfg)
    bad["model"]["point_head"]["cls_fcc"] = [1]
    with pytest.raises(ValueError, match="unknown key model.point_head.cls_fcc"):
        load_config(bad)
    bad = copy.deepcopy(cfg)
    del bad["train"]["lr"]
    with pytest.raises(ValueError, match="missing key train.lr"):
        load_config(bad)
    bad = copy.deepcopy(cfg)
    bad["data"]["num_points"] = "many"
    with pytest.raises(ValueError, match="data.num_points must be a number"):
        load_config(bad)
    bad = copy.deepcopy(cfg)
    bad["data"]["augment"]["gt_sampling"]["per_class"]["Truck"] = 3
    with pytest.raises(ValueError, match="unknown class 'Truck'"):
        load_config(bad)
    bad = copy.deepcopy(cfg)
    bad["model"]["mean_sizes"] = bad["model"]["mean_sizes"][:2]
    with pytest.raises(ValueError, match="mean_sizes"):
        load_config(bad)
    bad = copy.deepcopy(cfg)
    bad["model"]["point_head"]["heading_code"] = "bins"
    with pytest.raises(ValueError, match="heading_code must be one of direction, axis"):
        load_config(bad)
    bad = copy.deepcopy(cfg)
    bad["model"]["roi_head"]["size_anchor"] = "proposal"
    with pytest.raises(ValueError, match="size_anchor must be one of mean_size, roi"):
        load_config(bad)
    for scaling in ([1.2, 0.8], [0.0, 1.0], [1.0]):
        bad = copy.deepcopy(cfg)
        bad["data"]["augment"]["object_scaling"] = scaling
        with pytest.raises(ValueError, match="object_scaling must be"):
            load_config(bad)
    with pytest.raises(ValueError, match="unknown config 'tiny'"):
        load_config("tiny")
    with pytest.raises(FileNotFoundError):
        load_config(str(tmp_path / "nope.yaml"))
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ValueError, match="mapping"):
        load_config(str(tmp_path / "list.yaml"))


def test_config_file_round_trip(tmp_path):
    import yaml

    cfg = load_config("small")
    cfg["train"]["epochs"] = 3
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert load_config(str(path))["train"]["epochs"] == 3


# --------------------------------------------------------------------------- box coding


def random_boxes(n, seed=0):
    rng = np.random.default_rng(seed)
    b = np.column_stack(
        [
            rng.uniform(0, 60, n),
            rng.uniform(-20, 20, n),
            rng.uniform(-2, 0, n),
            rng.uniform(0.5, 5, n),
            rng.uniform(0.5, 2, n),
            rng.uniform(1, 2, n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )
    return torch.tensor(b, dtype=torch.float32)


def test_point_residual_coder_round_trip():
    coder = PointResidualCoder([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73]])
    boxes = random_boxes(50)
    pts = boxes[:, :3] + torch.randn(50, 3) * 0.5
    labels = torch.randint(0, 2, (50,))
    back = coder.decode(coder.encode(boxes, pts, labels), pts, labels)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-4)
    assert torch.allclose(torch.cos(back[:, 6] - boxes[:, 6]), torch.ones(50), atol=1e-5)
    with pytest.raises(ValueError):
        PointResidualCoder([[1, 2]])


def test_point_residual_coder_axis_heading_ignores_the_front():
    coder = PointResidualCoder([[3.9, 1.6, 1.56], [0.8, 0.6, 1.73]], heading_code="axis")
    boxes = random_boxes(60, 3)
    pts = boxes[:, :3] + torch.randn(60, 3) * 0.5
    labels = torch.randint(0, 2, (60,))
    codes = coder.encode(boxes, pts, labels)
    turned = boxes.clone()
    turned[:, 6] += math.pi  # the same box facing the other way
    assert torch.allclose(coder.encode(turned, pts, labels), codes, atol=1e-5)
    back = coder.decode(codes, pts, labels)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-4)
    assert (back[:, 6] >= -math.pi / 2).all() and (back[:, 6] < math.pi / 2).all()
    assert torch.allclose(torch.sin(back[:, 6] - boxes[:, 6]), torch.zeros(60), atol=1e-5)  # same axis
    with pytest.raises(ValueError, match="heading_code"):
        PointResidualCoder([[1, 2, 3]], heading_code="bins")


def test_roi_coder_round_trip_and_canonical_frame():
    rois, boxes = random_boxes(40, 1), random_boxes(40, 2)
    boxes[:, :3] = rois[:, :3] + torch.randn(40, 3) * 0.3
    canon = to_canonical(boxes, rois)
    back = RoIResidualCoder.decode(RoIResidualCoder.encode(canon, rois), rois)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-4)
    assert torch.allclose(torch.sin(back[:, 6] - boxes[:, 6]), torch.zeros(40), atol=1e-5)
    # Distances to the RoI centre are invariant under the canonical transform.
    assert torch.allclose(canon[:, :3].norm(dim=1), (boxes[:, :3] - rois[:, :3]).norm(dim=1), atol=1e-4)


def test_roi_coder_with_size_anchors():
    rois, boxes = random_boxes(30, 4), random_boxes(30, 5)
    boxes[:, :3] = rois[:, :3] + torch.randn(30, 3) * 0.3
    anchors = torch.tensor([[3.9, 1.6, 1.56]]).repeat(30, 1)
    canon = to_canonical(boxes, rois)
    codes = RoIResidualCoder.encode(canon, rois, anchors)
    assert torch.allclose(codes[:, 3:6], torch.log(boxes[:, 3:6] / anchors))  # not relative to the RoI
    assert torch.allclose(codes[:, :3], RoIResidualCoder.encode(canon, rois)[:, :3])
    back = RoIResidualCoder.decode(codes, rois, anchors)
    assert torch.allclose(back[:, :6], boxes[:, :6], atol=1e-4)
    # The same code decodes to the same size whatever the RoI's size.
    bigger = rois.clone()
    bigger[:, 3:6] *= 1.3
    assert torch.allclose(RoIResidualCoder.decode(codes, bigger, anchors)[:, 3:6], back[:, 3:6])


@pytest.mark.parametrize("anchor", ["mean_size", "roi"])
def test_roi_head_size_anchor(anchor):
    cfg = tiny_config()
    cfg["model"]["roi_head"]["size_anchor"] = anchor
    model = PointRCNN(cfg)
    rois = random_boxes(6, 6)
    labels = torch.tensor([1, 2, 3, 1, 2, 3])
    codes = torch.zeros(6, 7)
    sizes = model.roi_head.decode(codes, rois, labels)[:, 3:6]
    expect = torch.tensor(cfg["model"]["mean_sizes"])[labels - 1] if anchor == "mean_size" else rois[:, 3:6]
    assert torch.allclose(sizes, expect)
    assert "roi_head.mean_sizes" not in model.state_dict()  # checkpoints keep their layout


def test_box_corners_match_rote_boxes():
    from rote.geometry.boxes import points_in_boxes

    boxes = random_boxes(10, 3)
    corners = box_corners(boxes)
    centre_pull = boxes[:, None, :3] + (corners - boxes[:, None, :3]) * 0.99  # just inside each corner
    inside = points_in_boxes(centre_pull.reshape(-1, 3).numpy(), boxes.double().numpy())
    assert (inside == np.repeat(np.arange(10), 8)).all()


def test_roi_head_in_chunks_gives_the_numbers_of_one_pass():
    # Evaluation on a CPU encodes the RoIs in chunks (cache-friendly); batch
    # norm then uses running statistics, so the chunks must not change the result.
    from rote.models import roi_head as rh_mod

    torch.manual_seed(0)
    model = PointRCNN(tiny_config())
    batch = scene()
    with torch.no_grad():  # non-trivial running statistics
        model.train()
        model(batch)
    model.eval()
    head = model.roi_head
    xyz = batch["points"][..., :3]
    feats = torch.randn(xyz.shape[0], xyz.shape[1], model.backbone.out_channels)
    scores = torch.rand(xyz.shape[:2])
    n = 2 * rh_mod.EVAL_CHUNK_ON_CPU + 5  # two full chunks and a partial one
    rois = random_boxes(n, 7)
    rois[: n // 2, :3] = xyz[0, : n // 2]  # some RoIs around points, some empty
    index = torch.arange(n) % 2
    with torch.no_grad():
        cls, codes = head(xyz, feats, scores, rois, index)
        local, pooled, _ = head.pool(xyz, feats, scores, rois, index)
        ref_cls, ref_codes = head._encode(local, pooled)
    assert cls.shape == (n,) and codes.shape == (n, 7)
    # The same up to float rounding (a matrix product's kernel can depend on its row count).
    assert torch.allclose(cls, ref_cls, rtol=1e-5, atol=1e-7)
    assert torch.allclose(codes, ref_codes, rtol=1e-5, atol=1e-7)


# --------------------------------------------------------------------------- PointNet++ blocks


@pytest.mark.parametrize("channels", [1, 3, 4, 37])
def test_gather_points_matches_a_loop_in_values_and_gradients(channels):
    g = torch.Generator().manual_seed(channels)
    values = torch.randn(3, 20, channels, generator=g, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 20, (3, 6, 5), generator=g)
    idx[1] = 19  # every index the same: gradients pile up on one row
    out = gather_points(values, idx)
    ref = torch.stack([values[b][idx[b]] for b in range(3)])
    assert out.shape == (3, 6, 5, channels) and torch.equal(out, ref)
    weights = torch.randn(out.shape, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad((out * weights).sum(), values)
    (ref_grad,) = torch.autograd.grad((ref * weights).sum(), values)
    assert torch.allclose(grad, ref_grad, rtol=0, atol=1e-12)


@pytest.mark.parametrize("with_features", [True, False])
def test_set_abstraction_equals_the_mlp_on_explicitly_grouped_points(with_features):
    """SetAbstraction applies its first linear layer before grouping; the
    reference groups (xyz - centre, features) first, as PointNet++ is written."""
    from rote.models.pointnet2 import ball_query, furthest_point_sample

    torch.manual_seed(0)
    xyz = (torch.rand(2, 150, 3) * 6).double()
    feats = torch.rand(2, 150, 5).double() if with_features else None
    sa = SetAbstraction(20, [0.8, 1.6], [8, 16], 5 if with_features else 0, [[8, 16], [12, 8]]).double().eval()
    for m in sa.modules():  # non-trivial running statistics
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    new_xyz, new_f, centres = sa(xyz, feats)
    assert torch.equal(centres, furthest_point_sample(xyz, 20))
    outs = []
    for radius, k, mlp in zip(sa.radii, sa.nsamples, sa.mlps):
        idx, found = ball_query(xyz, new_xyz, radius, k)
        grouped = torch.stack(
            [
                torch.stack(
                    [
                        torch.cat(
                            [xyz[b, idx[b, m]] - new_xyz[b, m]] + ([feats[b, idx[b, m]]] if with_features else []),
                            dim=1,
                        )
                        for m in range(20)
                    ]
                )
                for b in range(2)
            ]
        )
        outs.append(mlp(grouped).amax(dim=2) * found[..., None])
    assert torch.allclose(new_f, torch.cat(outs, dim=2), rtol=1e-9, atol=1e-9)


def test_set_abstraction_and_feature_propagation_shapes():
    xyz = torch.rand(2, 200, 3) * 10
    feats = torch.rand(2, 200, 4)
    sa = SetAbstraction(50, [1.0, 2.0], [8, 16], 4, [[8, 16], [8, 32]])
    new_xyz, new_f, idx = sa(xyz, feats)
    assert new_xyz.shape == (2, 50, 3) and new_f.shape == (2, 50, 48) and idx.shape == (2, 50)
    assert torch.equal(new_xyz, torch.gather(xyz, 1, idx[..., None].expand(-1, -1, 3)))
    g_xyz, g_f, _ = SetAbstraction(None, [100.0], [8], 4, [[8, 16]])(xyz, feats)
    assert g_f.shape == (2, 1, 16)
    fp = FeaturePropagation([48 + 4, 32])
    out = fp(xyz, new_xyz, feats, new_f)
    assert out.shape == (2, 200, 32)
    out.sum().backward()  # differentiable end to end
    assert all(p.grad is not None for p in sa.parameters())


# --------------------------------------------------------------------------- PointRCNN


def test_pointrcnn_train_and_eval_outputs():
    torch.manual_seed(0)
    model = PointRCNN(tiny_config())
    batch = scene()
    model.train()
    losses = model(batch)
    for k in ("loss", "point_cls", "point_box", "rcnn_cls", "rcnn_box", "rcnn_corner"):
        assert torch.isfinite(losses[k]), k
    assert losses["loss"].requires_grad
    model.eval()
    with torch.no_grad():
        preds = model({"points": batch["points"]})
    assert len(preds) == 2
    for p in preds:
        assert p["boxes"].shape[1] == 7 and len(p["scores"]) == len(p["labels"]) == len(p["boxes"])
        assert (p["scores"] >= 0.1).all() and (p["labels"] >= 1).all() and (p["labels"] <= 3).all()
        assert (p["boxes"][:, 3:6] > 0).all()
    with pytest.raises(ValueError, match="points must be"):
        model({"points": batch["points"][..., :2]})


def test_refine_passes_run_the_head_again_on_its_own_boxes():
    """refine_passes k: the boxes of the head's k-th pass over its own
    output, the scores of the first; against the passes written out."""
    torch.manual_seed(3)
    model = PointRCNN(tiny_config()).eval()
    pts = scene(batch=2)["points"]
    with torch.no_grad():
        xyz, feats, cls_logits, box_codes = model._stage_one(pts)
        point_scores = torch.sigmoid(cls_logits).amax(dim=2)
        rois, labels, _, index = model.proposals(xyz, cls_logits, box_codes)
        cls, codes = model.roi_head(xyz, feats, point_scores, rois, index)
        boxes = [model.roi_head.decode(codes, rois, labels)]
        for _ in range(2):
            _, codes = model.roi_head(xyz, feats, point_scores, boxes[-1], index)
            boxes.append(model.roi_head.decode(codes, boxes[-1], labels))
        outputs = {}
        for passes in (1, 2, 3):
            model.config["model"]["roi_head"]["refine_passes"] = passes
            got = model({"points": pts})
            want = model._postprocess(boxes[passes - 1], torch.sigmoid(cls), labels, index, 2)
            for g, w in zip(got, want):
                assert torch.equal(g["boxes"], w["boxes"]) and torch.equal(g["scores"], w["scores"])
            outputs[passes] = torch.cat([g["boxes"] for g in got])
    assert not torch.equal(outputs[1], outputs[2])
    assert load_config("small")["model"]["roi_head"]["refine_passes"] == 2
    for bad in (0, 1.5):
        cfg = tiny_config()
        cfg["model"]["roi_head"]["refine_passes"] = bad
        with pytest.raises(ValueError, match="refine_passes must be a whole number"):
            load_config(cfg)


def test_losses_decrease_on_a_fixed_batch():
    torch.manual_seed(0)
    model = PointRCNN(tiny_config())
    model.train()
    batch = scene()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(30):
        losses = model(batch)
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        if first is None:
            first = {k: float(v.detach()) for k, v in losses.items()}
    last = {k: float(v.detach()) for k, v in model(batch).items()}
    assert last["loss"] < 0.5 * first["loss"]
    assert last["point_cls"] < first["point_cls"]
    assert last["point_box"] < first["point_box"]


def test_point_targets_and_ignored_boxes():
    model = PointRCNN(tiny_config())
    batch = scene(batch=1)
    xyz = batch["points"][..., :3]
    labels, targets = model.point_head.assign_targets(xyz, batch["gt_boxes"])
    from rote.geometry.boxes import points_in_boxes

    inside = points_in_boxes(xyz[0].numpy(), batch["gt_boxes"][0, :, :7].double().numpy())
    cls = batch["gt_boxes"][0, :, 7].long().numpy()
    expect = np.where(inside >= 0, cls[np.maximum(inside, 0)], 0)
    lab = labels[0].numpy()
    assert (lab[inside >= 0] == expect[inside >= 0]).all()
    assert set(np.unique(lab[inside < 0])) <= {0, -1}
    assert (targets[0][lab <= 0] == 0).all() and (targets[0][lab > 0].abs().sum(1) > 0).all()
    # A negative class marks an ignored box: its points leave the loss.
    ign = batch["gt_boxes"].clone()
    ign[0, 0, 7] = -1
    lab2, _ = model.point_head.assign_targets(xyz, ign)
    assert (lab2[0].numpy()[inside == 0] == -1).all()


def test_fbs_targets_reach_the_point_loss():
    from rote.method.fbs import fbs_targets

    model = PointRCNN(tiny_config())
    batch = scene(batch=1)
    xyz = batch["points"][..., :3]
    labels, _ = model.point_head.assign_targets(xyz, batch["gt_boxes"])
    pp = torch.rand(labels.shape)
    t, w = model.point_head.cls_targets(labels, pp)
    t_ref, w_ref = fbs_targets(labels[0].numpy(), pp[0].numpy(), 3)
    assert np.allclose(t[0].numpy(), t_ref) and np.allclose(w[0].numpy(), w_ref)
    # Persistent everywhere: no foreground target survives.
    t_bg, _ = model.point_head.cls_targets(labels, torch.ones_like(pp))
    assert t_bg.sum() == 0
    model.train()
    plain = model.point_head.loss(
        *model.point_head(model.backbone(xyz, None)), *model.point_head.assign_targets(xyz, batch["gt_boxes"])
    )
    fbs = model.point_head.loss(
        *model.point_head(model.backbone(xyz, None)),
        *model.point_head.assign_targets(xyz, batch["gt_boxes"]),
        ppscore=torch.zeros_like(pp),
    )
    # tau = 0 everywhere turns every background point into an all-ones target: a different loss.
    assert not torch.isclose(plain["point_cls"], fbs["point_cls"])
    assert torch.isclose(plain["point_box"], fbs["point_box"])


def test_checkpoint_round_trip(tmp_path):
    from rote.models import load_checkpoint
    from rote.training.trainer import save_checkpoint

    torch.manual_seed(1)
    model = PointRCNN(tiny_config()).eval()
    path = save_checkpoint(tmp_path / "m.pt", model.checkpoint())
    again = PointRCNN.from_checkpoint(path).eval()
    pts = scene(batch=1)["points"]
    with torch.no_grad():
        a, b = model({"points": pts})[0], again({"points": pts})[0]
    assert torch.equal(a["boxes"], b["boxes"]) and torch.equal(a["scores"], b["scores"])
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")
    torch.save({"x": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a rote PointRCNN checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_checkpoint_from_before_size_anchor_keeps_its_behaviour(tmp_path):
    from rote.models import load_model
    from rote.training.trainer import save_checkpoint

    cfg = tiny_config()
    cfg["model"]["roi_head"]["size_anchor"] = "roi"
    cfg["data"]["augment"]["object_scaling"] = [1.0, 1.0]
    cfg["model"]["roi_head"]["refine_passes"] = 1
    torch.manual_seed(2)
    model = PointRCNN(cfg).eval()
    old = model.checkpoint()
    del old["config"]["model"]["roi_head"]["size_anchor"], old["config"]["data"]["augment"]["object_scaling"]
    del old["config"]["model"]["roi_head"]["refine_passes"]
    again = load_model(save_checkpoint(tmp_path / "old.pt", old)).eval()
    assert again.config["model"]["roi_head"]["size_anchor"] == "roi"
    assert again.config["model"]["roi_head"]["refine_passes"] == 1
    assert again.config["data"]["augment"]["object_scaling"] == [1.0, 1.0]
    rois = random_boxes(4, 7)
    assert torch.allclose(again.roi_head.decode(torch.zeros(4, 7), rois, torch.ones(4))[:, 3:6], rois[:, 3:6])
    pts = scene(batch=1)["points"]
    with torch.no_grad():
        a, b = model({"points": pts})[0], again({"points": pts})[0]
    assert torch.equal(a["boxes"], b["boxes"])


def test_rois_on_ignored_boxes_are_sampled_neither_foreground_nor_background():
    head = PointRCNN(tiny_config()).roi_head
    real = [10.0, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0, 1.0]
    ignored = [20.0, 5.0, -1.0, 3.9, 1.6, 1.5, 0.0, -1.0]  # a negative class: ST3D's uncertain box
    gt = torch.tensor([real, ignored])
    # RoIs on the real box, on the ignored box (shifted by 0-0.8 m) and far from both.
    rois = [[10.0 + 0.1 * i, 0.0, -1.0, 3.9, 1.6, 1.5, 0.0] for i in range(4)]
    rois += [[20.0 + 0.2 * i, 5.0, -1.0, 3.9, 1.6, 1.5, 0.0] for i in range(5)]
    rois += [[40.0 + 2.0 * i, -10.0, -1.0, 3.9, 1.6, 1.5, 0.0] for i in range(6)]
    rois = torch.tensor(rois)
    labels = torch.ones(len(rois), dtype=torch.long)
    chosen, _, _, iou, _ = head.sample(rois, labels, gt, generator=torch.Generator().manual_seed(0))
    assert len(chosen) == head.cfg["sampler"]["roi_per_image"]
    on_ignored = (chosen[:, 0] >= 19.9) & (chosen[:, 0] <= 21.0)
    assert not on_ignored.any()
    assert (iou > 0.5).any() and (iou == 0).any()  # foreground and background are still drawn
    # Without the ignored box, the same RoIs are background candidates and get drawn.
    chosen_all, *_ = head.sample(rois, labels, gt[:1], generator=torch.Generator().manual_seed(0))
    assert ((chosen_all[:, 0] >= 19.9) & (chosen_all[:, 0] <= 21.0)).any()
