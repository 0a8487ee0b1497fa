# PV-RCNN (Shi et al., CVPR 2020) with the sizes of OpenPCDet's KITTI config
# (tools/cfgs/kitti_models/pv_rcnn.yaml). This file is the schema of every
# PV-RCNN config. Your own config can name it (or small) with `base:` and set
# only the keys it changes (docs/detectors.md). The data pipeline (point
# sampling, augmentations) is in pvrcnn_pipeline.yaml.

model:
  classes: [Car, Pedestrian, Cyclist]
  voxel:
    size: [0.05, 0.05, 0.1]           # vx vy vz, metres
    max_points_per_voxel: 5
    max_voxels: {train: 16000, test: 40000}
  backbone_3d:                        # VoxelBackBone8x
    channels: [16, 16, 32, 64, 64]    # conv_input, stage 1 (1x), 2 (2x), 3 (4x), 4 (8x)
    out_channels: 128                 # the output conv along z
  backbone_2d:                        # BaseBEVBackbone
    layer_nums: [5, 5]
    layer_strides: [1, 2]
    num_filters: [128, 256]
    upsample_strides: [1, 2]
    num_upsample_filters: [256, 256]
  anchor_head:                        # AnchorHeadSingle
    anchors:                          # bottom: anchor bottom height; IoU (BEV) thresholds per class
      - {name: Car, size: [3.9, 1.6, 1.56], bottom: -1.78, matched: 0.6, unmatched: 0.45}
      - {name: Pedestrian, size: [0.8, 0.6, 1.73], bottom: -0.6, matched: 0.5, unmatched: 0.35}
      - {name: Cyclist, size: [1.76, 0.6, 1.73], bottom: -0.6, matched: 0.5, unmatched: 0.35}
    rotations: [0.0, 1.57]
    dir_offset: 0.78539
    dir_limit_offset: 0.0
    num_dir_bins: 2
    focal_alpha: 0.25
    focal_gamma: 2.0
    cls_weight: 1.0
    loc_weight: 2.0
    dir_weight: 0.2
  vsa:                                # VoxelSetAbstraction
    num_keypoints: 2048
    out_channels: 128
    layers:
      raw_points: {radii: [0.4, 0.8], nsamples: [16, 16], mlps: [[16, 16], [16, 16]]}
      x_conv1: {radii: [0.4, 0.8], nsamples: [16, 16], mlps: [[16, 16], [16, 16]]}
      x_conv2: {radii: [0.8, 1.2], nsamples: [16, 32], mlps: [[32, 32], [32, 32]]}
      x_conv3: {radii: [1.2, 2.4], nsamples: [16, 32], mlps: [[64, 64], [64, 64]]}
      x_conv4: {radii: [2.4, 4.8], nsamples: [16, 32], mlps: [[64, 64], [64, 64]]}
  point_head:                         # PointHeadSimple on the pre-fusion keypoint features
    cls_fc: [256, 256]
    gt_extra_width: [0.2, 0.2, 0.2]
    focal_alpha: 0.25
    focal_gamma: 2.0
    cls_weight: 1.0
  proposal:
    train: {nms_pre: 9000, nms_post: 512, nms_thresh: 0.8}
    test: {nms_pre: 1024, nms_post: 100, nms_thresh: 0.7}
  roi_head:                           # PVRCNNHead
    grid_size: 6
    radii: [0.8, 1.6]
    nsamples: [16, 16]
    mlps: [[64, 64], [64, 64]]
    shared_fc: [256, 256]
    cls_fc: [256, 256]
    reg_fc: [256, 256]
    dropout: 0.3
    cls_weight: 1.0
    reg_weight: 1.0
    corner_weight: 1.0
    sampler:
      roi_per_image: 128
      fg_ratio: 0.5
      reg_fg_thresh: 0.55
      cls_fg_thresh: 0.75
      cls_bg_thresh: 0.25
      cls_bg_thresh_lo: 0.1
      hard_bg_ratio: 0.8
      gt_jitter_rois: 0               # extra jittered ground-truth RoIs per box (0 = proposals only)
  post:
    score_thresh: 0.1
    nms_thresh: 0.1
    max_boxes: 500

data:
  point_range: [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]   # xmin ymin zmin xmax ymax zmax, LiDAR frame
  use_intensity: true

train:                                # adam_onecycle
  batch_size: 2
  epochs: 80
  lr: 0.01
  weight_decay: 0.01
  div_factor: 10.0
  pct_start: 0.4
  moms: [0.95, 0.85]
  grad_clip: 10.0
  seed: 0
