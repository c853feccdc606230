# Dual-quaternion blend of a sparse lattice of node transforms. Schema: plugins/deformers/dq_grid.py
defaults:
  - /schema/deformer/dq_grid@_here_
  - /encoder@pos_encoder: fourier
  - /encoder@code_encoder: identity
  - _self_
