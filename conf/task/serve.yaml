# The live round table over WebRTC:
#   python -m framework.run task=serve avatar=<file> stream.source=<clip | 0>
defaults:
  - /schema/task/serve@_here_
  - _self_
