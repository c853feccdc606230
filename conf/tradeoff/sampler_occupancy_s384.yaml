# @package _global_
# Sampler axis: occupancy grid, 384 marching steps along the box diagonal (fine step).
defaults:
  - override /sampler: occupancy
sampler:
  num_steps: 384
