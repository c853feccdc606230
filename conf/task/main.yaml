# The default job: preprocess -> train -> evaluate -> render (python -m framework.run).
defaults:
  - /schema/task/main@_here_
  - _self_
