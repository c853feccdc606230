# Evaluate a checkpoint: python -m framework.run task=evaluate evaluate.checkpoint=<file>
defaults:
  - /schema/task/evaluate@_here_
  - _self_
