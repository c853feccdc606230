# @package _global_
# Recommended by task=analyze for /tmp/roundtable-analyze-bench/pre/dataset (2026-12-14):
#   the head fills 53% of the scene box: an occupancy grid skips the other 47%
#   45% of the landmarks move (up to 14.9 mm); 9 nodes per side reproduce it within 0.93 mm; nodes are needed in 34% of the box
#   the box spans 35 pixels in the training views: hash levels finer than 71 cells are unsupervised; 5 levels up to 115 instead of 8 up to 512
defaults:
  - fast
  - override /deformer: dq_grid
  - override /sampler: occupancy
  - override /encoder: hash
  - _self_
encoder:
  num_levels: 5
  max_resolution: 115
deformer:
  resolution: 9
  region: [-0.0910, -0.0733, -0.1222, 0.0910, 0.1620, 0.0109]
