# @package _global_
# Deformer axis: DQ node lattice, 8 nodes along the longest side (coarse spacing).
defaults:
  - override /deformer: dq_grid
deformer:
  resolution: 8
