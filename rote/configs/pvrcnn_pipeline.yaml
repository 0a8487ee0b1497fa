# The data pipeline of PV-RCNN, whose configs describe the network only:
# rote.training.data.pipeline_config adds these keys to a PV-RCNN config
# (the keys mean what they mean in pointrcnn_paper.yaml). OpenPCDet's
# pv_rcnn.yaml augmentations, and no point sampling, as voxels need none;
# ground-truth sampling keeps only the config's own classes.

data:
  num_points: null            # keep every point; collate pads the batch (PAD_COORDINATE)
  front_view: true            # keep the points inside the camera image only
  far_depth: 40.0             # unused without sampling
  augment:
    flip: true                # mirror y with probability 0.5
    rotation: 0.785398        # uniform heading in [-r, r] radians
    scaling: [0.95, 1.05]
    object_scaling: [1.0, 1.0]  # per-object factor range (points and box); [1, 1] = off
    gt_sampling:
      enabled: true
      per_class: {Car: 15, Pedestrian: 10, Cyclist: 10}   # objects per scene after sampling
      min_points: {Car: 5, Pedestrian: 5, Cyclist: 5}

train:
  workers: 0                  # data loader processes
  log_every: 10               # iterations between JSONL loss records
