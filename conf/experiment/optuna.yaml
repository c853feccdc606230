# @package _global_
# Multi-objective search (maximise psnr_val, minimise ms_per_frame) with Hydra's Optuna sweeper
# (NSGA-II), jobs run by the joblib launcher (local processes; hydra/launcher=submitit_slurm for
# a cluster). The Pareto front of the trials is in optimization_results.yaml and <sweep dir>/report.
#   python -m framework.run -m +experiment=optuna [hydra.sweeper.n_trials=32]
defaults:
  - override /preset: fast
  - override /hydra/sweeper: optuna
  - override /hydra/sweeper/sampler: nsgaii
  - override /hydra/launcher: joblib
  - _self_

objectives: [psnr_val, ms_per_frame]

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
    direction: [maximize, minimize]
    study_name: roundtable-tradeoff
    storage: null
    n_trials: 16
    n_jobs: 2
    sampler:
      seed: 0
      population_size: 8  # generations of 8 trials (the default 50 would be random search here)
    params:
      encoder: choice(fourier, hash)
      deformer: choice(none, offset, dq_grid)
      sampler: choice(uniform, occupancy)
      data.image_size: choice(32, 48, 64)
  launcher:
    n_jobs: 2
  callbacks:
    report:
      _target_: framework.tasks.report.ReportCallback
      retime_rounds: 3  # every checkpoint re-timed side by side once the sweep ends
      quality: [psnr_val]
