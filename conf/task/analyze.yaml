# What a scene needs (occupied volume, deformation, code spread) and a recommended preset:
# python -m framework.run task=analyze task.dataset=<dataset dir> [avatar=<file>]
defaults:
  - /schema/task/analyze@_here_
  - _self_
