# Bake a trained avatar: python -m framework.run task=bake avatar=<checkpoint.pt>
# Options: bake.* (framework/core/config.py BakeConfig). The output loads wherever a checkpoint does.
defaults:
  - /schema/task/bake@_here_
  - _self_
