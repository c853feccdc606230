# @package _global_
# The full product of the trade-off axes at the fast preset (24 jobs): for a wider launcher, e.g.
#   python -m framework.run -m +experiment=tradeoff_grid hydra/launcher=joblib hydra.launcher.n_jobs=8
#   python -m framework.run -m +experiment=tradeoff_grid hydra/launcher=submitit_slurm \
#       hydra.launcher.partition=<partition> hydra.launcher.timeout_min=60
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
      encoder: fourier,hash
      deformer: none,offset,dq_grid
      sampler: uniform,occupancy
      data.image_size: 32,64
  callbacks:
    report:
      _target_: framework.tasks.report.ReportCallback
      retime_rounds: 3  # every checkpoint re-timed side by side once the sweep ends
