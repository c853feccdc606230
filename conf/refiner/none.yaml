# No per-frame correction. Schema: plugins/refiners/per_frame.py
defaults:
  - /schema/refiner/none@_here_
  - _self_
