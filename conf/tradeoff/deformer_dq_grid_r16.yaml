# @package _global_
# Deformer axis: DQ node lattice, 16 nodes along the longest side (fine spacing).
defaults:
  - override /deformer: dq_grid
deformer:
  resolution: 16
