# PointRCNN with OpenPCDet's default sizes (tools/cfgs/kitti_models/pointrcnn.yaml):
# 16,384 input points, a 4-level multi-scale-grouping PointNet++ backbone,
# 512 proposals in training / 100 at test, 512 pooled points per proposal.
# This file is the schema of every PointRCNN config. Your own config can name it
# (or small) with `base:` and set only the keys it changes (docs/detectors.md).

model:
  classes: [Car, Pedestrian, Cyclist]
  mean_sizes: [[3.9, 1.6, 1.56], [0.8, 0.6, 1.73], [1.76, 0.6, 1.73]]  # dx dy dz per class
  backbone:
    sa:
      - {npoint: 4096, radii: [0.1, 0.5], nsamples: [16, 32], mlps: [[16, 16, 32], [32, 32, 64]]}
      - {npoint: 1024, radii: [0.5, 1.0], nsamples: [16, 32], mlps: [[64, 64, 128], [64, 96, 128]]}
      - {npoint: 256, radii: [1.0, 2.0], nsamples: [16, 32], mlps: [[128, 196, 256], [128, 196, 256]]}
      - {npoint: 64, radii: [2.0, 4.0], nsamples: [16, 32], mlps: [[256, 256, 512], [256, 384, 512]]}
    fp: [[128, 128], [256, 256], [512, 512], [512, 512]]
  point_head:
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    gt_extra_width: [0.2, 0.2, 0.2]   # metres added to each box size; points in the margin are ignored
    heading_code: axis          # axis: (cos 2t, sin 2t), front-blind; direction: (cos t, sin t) as OpenPCDet
    focal_alpha: 0.25
    focal_gamma: 2.0
    cls_weight: 1.0
    reg_weight: 1.0
    fbs: {tau_l: 0.2, tau_u: 0.8, preset: paper}   # FB-S (docs/method.md §4), used when the batch has PP-scores
  proposal:
    train: {nms_pre: 9000, nms_post: 512, nms_thresh: 0.8}
    test: {nms_pre: 9000, nms_post: 100, nms_thresh: 0.85}
  roi_head:
    num_points: 512
    pool_extra_width: 1.0       # metres added on every side of a proposal before pooling
    depth_normalizer: 70.0
    size_anchor: mean_size      # sizes regressed against the class mean (original PointRCNN), or roi (OpenPCDet)
    # Stage two learns sizes from the points (docs/experiments/2026-12-18-roi-size.md): in training each
    # sampled RoI's points, the RoI and its target are scaled per axis (x, y, z) by a log-uniform factor in
    # [lo, hi] ([] = off), and the box layers get the foreground score binned along the RoI's x, y and z
    # axes ([lo, hi, bins] in metres each; [] = off).
    size_augment: [[0.8, 1.25], [0.9, 1.11], [0.9, 1.11]]
    extent_bins: [[-4.0, 4.0, 32], [-2.0, 2.0, 16], [-2.0, 2.0, 8]]
    # At test time the head refines the proposals, then (passes >= 2) its own refined boxes again: a box
    # closer to the object pools its points better (docs/experiments/2026-12-22-refine-passes.md). The
    # scores stay those of the first pass. Training is one pass either way.
    refine_passes: 2
    use_bn: false
    xyz_up: [128, 128]
    sa:
      - {npoint: 128, radius: 0.2, nsample: 16, mlp: [128, 128, 128]}
      - {npoint: 32, radius: 0.4, nsample: 16, mlp: [128, 128, 256]}
      - {npoint: null, radius: 100.0, nsample: 16, mlp: [256, 256, 512]}
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.0
    cls_weight: 1.0
    reg_weight: 1.0
    corner_weight: 1.0
    sampler:
      roi_per_image: 128
      fg_ratio: 0.5
      reg_fg_thresh: 0.55
      cls_fg_thresh: 0.6
      cls_bg_thresh: 0.45
      cls_bg_thresh_lo: 0.1
      hard_bg_ratio: 0.8
      gt_jitter_rois: 0          # extra RoIs per ground-truth box, jittered (0 = proposals only)
  post:
    score_thresh: 0.1
    nms_thresh: 0.1
    max_boxes: 500

data:
  num_points: 16384
  point_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]   # xmin ymin zmin xmax ymax zmax, LiDAR frame
  front_view: true            # keep the points inside the camera image only
  far_depth: 40.0             # sampling keeps points beyond this depth first (OpenPCDet)
  use_intensity: false
  augment:
    flip: true                # mirror y with probability 0.5
    rotation: 0.785398        # uniform heading in [-r, r] radians
    scaling: [0.95, 1.05]
    object_scaling: [1.0, 1.0]  # per-object factor range (points and box); [1, 1] = off
    gt_sampling:
      enabled: true
      per_class: {Car: 20, Pedestrian: 15, Cyclist: 15}   # objects per scene after sampling
      min_points: {Car: 5, Pedestrian: 5, Cyclist: 5}

train:
  batch_size: 2
  epochs: 80
  lr: 0.0015                  # one-cycle maximum
  weight_decay: 0.01
  div_factor: 10.0
  pct_start: 0.4
  moms: [0.95, 0.85]
  grad_clip: 10.0
  seed: 0
  workers: 4                  # data loader processes
  log_every: 10               # iterations between JSONL loss records
