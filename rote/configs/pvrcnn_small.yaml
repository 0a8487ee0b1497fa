# PV-RCNN scaled down for a 2-core CPU: 0.2 m voxels in x/y over the
# evaluation's 0-80 m x +-40 m range (a 50 x 50 BEV map), slim channels, 512 keypoints,
# fewer proposals and RoIs, jittered ground-truth RoIs so that the
# refinement head learns from the first epochs.
# The paper config with these keys changed: what a key means is written there.

base: pvrcnn_paper

model:
  voxel:
    size: [0.2, 0.2, 0.1]
    max_voxels: {train: 12000, test: 16000}
  backbone_3d:
    channels: [16, 16, 32, 32, 32]
    out_channels: 32
  backbone_2d:
    layer_nums: [2, 2]
    num_filters: [64, 128]
    num_upsample_filters: [64, 64]
  vsa:
    num_keypoints: 512
    out_channels: 64
    layers:
      raw_points: {mlps: [[8, 8], [8, 8]]}
      x_conv1: {mlps: [[8, 8], [8, 8]]}
      x_conv2: {nsamples: [16, 16], mlps: [[16, 16], [16, 16]]}
      x_conv3: {nsamples: [16, 16], mlps: [[32, 32], [32, 32]]}
      x_conv4: {nsamples: [16, 16], mlps: [[32, 32], [32, 32]]}
  point_head:
    cls_fc: [64, 64]
  proposal:
    train: {nms_pre: 2048, nms_post: 128, nms_thresh: 0.8}
    test: {nms_pre: 1024, nms_post: 64, nms_thresh: 0.7}
  roi_head:
    mlps: [[16, 16], [16, 16]]
    shared_fc: [128, 128]
    cls_fc: [128, 128]
    reg_fc: [128, 128]
    dropout: 0.0
    sampler:
      roi_per_image: 32
      gt_jitter_rois: 2               # 2 jittered copies of each ground-truth box join the RoIs

data:
  point_range: [0.0, -40.0, -3.0, 80.0, 40.0, 1.0]   # all of the evaluation's 0-80 m
  use_intensity: false

train:
  epochs: 12                          # competence: docs/experiments/2026-12-13-detector-competence.md
  lr: 0.003
