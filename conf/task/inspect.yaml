# Validate the configured components and list every registered option (cheap; good for sweeps).
defaults:
  - /schema/task/inspect@_here_
  - _self_
