# @package _global_
# Deformer axis: rigid (no deformation: expressions only through the colour code).
defaults:
  - override /deformer: none
