# `rote demo --preset small` (the default): a 2-core CPU in about 20 minutes.
# The `full` preset with these changes.
base: full

source: {traversals: 3}
# 165 m of each drive for train (112 scans) and 215 m for val (146 scans): the
# intervals of a difference shrink with the number of val objects
# (docs/experiments/2026-12-18-roi-size.md).
target: {traversals: 3, route_length: 440.0, val_fraction: 0.557}
source_val: {route_length: 300.0}
config: small
source_epochs: 8
in_domain_epochs: 4
in_domain_init: source
sn_epochs: 1
rounds: 2
# One round over 112 target scans is a few dozen steps; at the configs' learning
# rates (docs/method.md §5) such a round degrades the source model even on its
# own filtered detections (docs/demo.md, "Presets"). Both detectors.
self_training_lr: 1.0e-4
# The ablation rows (Table 3) would take the preset past its 20 minutes on 2
# cores: `rote demo --ablation` runs them.
runs: [rote-da, vanilla, st3d]
# PV-RCNN rows: off here (its source training alone is most of the preset's
# time on 2 cores); `rote demo --pvrcnn` adds rote-da and vanilla.
pvrcnn_runs: []
pvrcnn_config: small
