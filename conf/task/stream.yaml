# The live path: python -m framework.run task=stream avatar=<file> stream.source=<clip|0>
defaults:
  - /schema/task/stream@_here_
  - _self_
