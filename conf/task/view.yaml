# The interactive viewer: python -m framework.run task=view view.checkpoint=<file>
defaults:
  - /schema/task/view@_here_
  - _self_
