# Instant-NGP multiresolution hash grid over the unit cube. Schema: plugins/encoders/hash.py
defaults:
  - /schema/encoder/hash@_here_
  - _self_
