# The interactive viewer: python -m framework.run task=view avatar=<file>
defaults:
  - /schema/task/view@_here_
  - _self_
