# @package _global_
# Sampler axis: occupancy grid, 128 marching steps along the box diagonal (coarse step).
defaults:
  - override /sampler: occupancy
sampler:
  num_steps: 128
