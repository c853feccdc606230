# Per-point offset MLP (D-NeRF style). Schema: plugins/deformers/offset.py
defaults:
  - /schema/deformer/offset@_here_
  - /encoder@pos_encoder: fourier
  - /encoder@code_encoder: identity
  - _self_
