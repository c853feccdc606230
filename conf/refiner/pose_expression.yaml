# Per-frame camera corrections and expression-code offsets.. Schema: plugins/refiners/per_frame.py
defaults:
  - /schema/refiner/pose_expression@_here_
  - _self_
