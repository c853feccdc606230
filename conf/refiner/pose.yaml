# Per-frame se(3) camera corrections.. Schema: plugins/refiners/per_frame.py
defaults:
  - /schema/refiner/pose@_here_
  - _self_
