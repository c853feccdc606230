# The trained field as ONNX, verified: python -m framework.run task=export avatar=<file>
defaults:
  - /schema/task/export@_here_
  - _self_
