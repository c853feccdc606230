# Procedural talking head with ground truth (no downloads). Schema: framework/data/synthetic.py
defaults:
  - /schema/data/synthetic@_here_
  - _self_
