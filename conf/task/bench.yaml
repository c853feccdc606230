# Time a frame by Table-4.1 category: python -m framework.run task=bench [avatar=<file>]
# Options: bench.* (framework/core/config.py BenchConfig). Compare a -m sweep with task=report.
defaults:
  - /schema/task/bench@_here_
  - _self_
