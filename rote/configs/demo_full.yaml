# `rote demo --preset full`: the paper's detector (the `paper` configs) and the
# world presets' default sizes; meant for a GPU. Every demo preset has exactly
# these keys: a preset file with `base: full` (or `base: small`) sets only what
# it changes (docs/demo.md, "Presets").

seed: 0
# The worlds: a world preset of `rote simulate` and what the demo changes in it
# (traversals, route_length, val_fraction, split_gap, azimuth_steps; `split`: the
# source model's training split; `traffic_of`: another preset's traffic).
source: {preset: kitti-like, traversals: 5, route_length: 500.0, split: trainval}
target: {preset: lyft-like, traversals: 5, route_length: 500.0}
# The held-out source-domain world has the target's traffic, so that the gap of
# a class is measured at the target's prevalence.
source_val: {preset: kitti-like, traversals: 3, route_length: 500.0, traffic_of: lyft-like}
ppscore: {mode: map, radius: 0.3}
# PointRCNN: a built-in config (`paper`, `small`) or a YAML file, and keys it changes.
config: paper
config_overrides: {}
source_epochs: null        # null: the config's
max_source_scans: null     # null: every scan
in_domain_epochs: null
in_domain_init: scratch    # the In Domain model: `scratch` or fine-tuned from the `source` model
sn_epochs: 2
rounds: 10
epochs_per_round: 1
self_training_lr: null     # the config's: 1.5e-3, as the paper
max_target_scans: null
# Self-training runs: rote-da, vanilla, st3d and the ablation rows of the
# paper's Table 3 (pof, fbf_fbs, pof_fbs, pof_fbf).
runs: [rote-da, vanilla, st3d, pof, fbf_fbs, pof_fbs, pof_fbf]
# PV-RCNN rows (rote-da, vanilla, st3d; empty: none).
pvrcnn_runs: [rote-da, vanilla]
pvrcnn_config: paper
pvrcnn_epochs: null
