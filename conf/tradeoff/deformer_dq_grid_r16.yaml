# @package _global_
# Deformer axis: DQ node lattice, 16 nodes along the longest side (fine spacing). 16 is also the
# default, so this job repeats the baseline on purpose: the gap between the two is the
# run-to-run noise of a time-budgeted job, the yardstick for every other difference.
defaults:
  - override /deformer: dq_grid
deformer:
  resolution: 16
