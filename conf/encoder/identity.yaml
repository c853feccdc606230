# x -> scale * x (no parameters). Schema: plugins/encoders/identity.py
defaults:
  - /schema/encoder/identity@_here_
  - _self_
