# Evaluate a checkpoint: python -m framework.run task=evaluate avatar=<file>
defaults:
  - /schema/task/evaluate@_here_
  - _self_
