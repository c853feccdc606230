# @package _global_
# Deformer axis: per-sample offset MLP (D-NeRF).
defaults:
  - override /deformer: offset
