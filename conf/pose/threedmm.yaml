# Training pose: clip-level morphable-model fit (shared identity). Schema: plugins/pose/threedmm.py
defaults:
  - /schema/pose/threedmm@_here_
  - _self_
