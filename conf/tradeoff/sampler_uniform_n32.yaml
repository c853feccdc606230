# @package _global_
# Sampler axis: 32 uniform samples per ray through the box.
defaults:
  - override /sampler: uniform
sampler:
  num_samples: 32
