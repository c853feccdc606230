# Occupancy grid: fixed-step marching that skips empty cells. Schema: plugins/samplers/occupancy.py
defaults:
  - /schema/sampler/occupancy@_here_
  - _self_
