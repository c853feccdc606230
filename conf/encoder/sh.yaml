# Real spherical harmonics of view directions (degree^2 outputs). Schema: plugins/encoders/sh.py
defaults:
  - /schema/encoder/sh@_here_
  - _self_
