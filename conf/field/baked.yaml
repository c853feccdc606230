# Baked sparse grid + per-ray shading MLP (written by task=bake). Schema: framework/training/bake.py
defaults:
  - /schema/field/baked@_here_
  - /encoder@dir_encoder: sh
  - /encoder@code_encoder: identity
  - _self_
