# Density + colour MLPs; nested encoder slots for view direction and expression code.
# Schema: plugins/fields/nerf.py. Swap a slot: encoder@field.dir_encoder=fourier
defaults:
  - /schema/field/nerf@_here_
  - /encoder@dir_encoder: sh
  - /encoder@code_encoder: identity
  - _self_
