# PointRCNN scaled down to train on the built-in worlds on a 2-core CPU:
# 4,096 input points, a 3-level slim backbone (512/128/32 centres), 512
# proposals in training and 256 at test, 128 pooled points per proposal, 32
# sampled RoIs per scan plus jittered copies of the ground truth as extra
# RoIs so that stage two learns from the first epochs.
# The paper config with these keys changed: what a key means is written there.

base: pointrcnn_paper

model:
  backbone:
    sa:
      - {npoint: 512, radii: [0.5, 1.0], nsamples: [16, 16], mlps: [[16, 32], [16, 32]]}
      - {npoint: 128, radii: [1.0, 2.0], nsamples: [16, 16], mlps: [[64, 96], [64, 96]]}
      - {npoint: 32, radii: [2.0, 4.0], nsamples: [16, 16], mlps: [[128, 192], [128, 192]]}
    fp: [[64, 64], [128, 128], [128, 128]]
  point_head:
    cls_fc: [64, 64]
    reg_fc: [64, 64]
  # Proposals are NMS'd over all classes at once, and a car's points give many
  # near-duplicate boxes that crowd out the small classes: 512 in training (as
  # the paper config) and 256 at test; test NMS at 0.8, as near-duplicate
  # proposals at 0.85 left objects without one. Measurements:
  # docs/experiments/2026-12-14-small-demo-runs.md ("The proposal fix") and
  # docs/experiments/2026-12-13-detector-competence.md.
  proposal:
    train: {nms_pre: 2048, nms_post: 512, nms_thresh: 0.8}
    test: {nms_pre: 2048, nms_post: 256, nms_thresh: 0.8}
  roi_head:
    num_points: 128
    use_bn: true
    xyz_up: [64, 64]
    sa:
      - {npoint: 32, radius: 0.4, nsample: 16, mlp: [64, 64]}
      - {npoint: 8, radius: 0.8, nsample: 16, mlp: [64, 128]}
      - {npoint: null, radius: 100.0, nsample: 16, mlp: [128, 256]}
    cls_fc: [128, 128]
    reg_fc: [128, 128]
    sampler:
      roi_per_image: 32
      gt_jitter_rois: 2          # 2 jittered copies of each ground-truth box join the RoIs

data:
  num_points: 4096
  point_range: [0.0, -40.0, -3.0, 80.0, 40.0, 1.0]   # all of the evaluation's 0-80 m

train:
  epochs: 12
  workers: 0                  # data loading in the training process
