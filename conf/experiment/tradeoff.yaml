# @package _global_
# The speed/accuracy sweep (issue 7, README): task=main at the fast preset, one job per variant in
# conf/tradeoff/ -- each changes one axis of the preset: encoder (fourier / hash table size and
# levels), deformer (none / offset / dq_grid node spacing), sampler (uniform N / occupancy step),
# image size. One axis at a time keeps it to 14 jobs on 2 CPU cores; tradeoff_grid.yaml is the
# full product for a wider launcher.
#   python -m framework.run -m +experiment=tradeoff
# The report (table, frontier.png) lands in <sweep dir>/report; or: task=report sweep_dir=<dir>
defaults:
  - override /preset: fast
  - _self_

# A fixed step budget, not the preset's 60 s: with a time budget a job that meets a busy
# minute of the machine trains fewer steps, so its quality measured the machine, not the
# components (seen on the first run here: 2x fewer steps for identical configs). Steps make
# quality deterministic; what a component costs to train is the train_seconds column.
train:
  steps: 200
  max_seconds: 0

# jobs that share the data preprocess it once (framework/data/cache.py)
data:
  cache_dir: ${hydra:sweep.dir}/datasets

hydra:
  sweeper:
    params:
      +tradeoff: glob(*)
  callbacks:
    report:
      _target_: framework.tasks.report.ReportCallback
      retime_rounds: 3  # every checkpoint re-timed side by side once the sweep ends
