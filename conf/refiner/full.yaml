# Per-frame camera, expression-code offset and colour affine (exposure, white balance).. Schema: plugins/refiners/per_frame.py
defaults:
  - /schema/refiner/full@_here_
  - _self_
