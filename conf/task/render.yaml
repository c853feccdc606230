# Novel views of a trained avatar: python -m framework.run task=render avatar=<file>
defaults:
  - /schema/task/render@_here_
  - _self_
