# Novel views of a trained avatar: python -m framework.run task=render render.checkpoint=<file>
defaults:
  - /schema/task/render@_here_
  - _self_
