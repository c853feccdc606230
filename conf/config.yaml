# Roundtable's primary config. Each group below is one registry kind (see framework/core/registry.py);
# `python -m framework.run --help` lists every option, third-party ones included.
defaults:
  - roundtable_schema
  - encoder: hash
  - deformer: dq_grid
  - sampler: occupancy
  - field: nerf
  - pose: threedmm
  - refiner: none
  - data: synthetic
  - task: main
  - _self_
  # last, so a preset's budgets override the defaults above (the command line still wins)
  - preset: balanced

hydra:
  help:
    app_name: roundtable
    header: |
      Roundtable: expression-driven NeRF head avatars for VR video conferencing.

      Usage: python -m framework.run [task=<task>] [group=option ...] [key=value ...]
             python -m framework.run -m encoder=fourier,hash task=<task>     (a sweep)
    footer: |
      Groups named after a registry kind (encoder, deformer, sampler, field, pose, task) choose
      a registered component; schema/<kind> lists every registered schema of that kind (the
      typed configs the options build on). Slots take a kind twice, e.g.
      encoder@field.dir_encoder=fourier. Third-party plugins add options here once installed.
      --cfg job prints the composed config; --hydra-help shows Hydra's own flags.
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      $APP_CONFIG_GROUPS

      == Config (defaults) ==
      $CONFIG

      ${hydra.help.footer}
  run:
    # sub-second time: two runs started in the same second must not share a directory
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S.%f}_${hydra.job.override_dirname}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S.%f}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  callbacks:
    # a sweep's failed jobs, listed when it ends (exit code 2); framework/run.py
    sweep_summary:
      _target_: framework.run.SweepSummary
  job:
    config:
      override_dirname:
        # paths would become nested directories in a job's name
        exclude_keys: [task, sweep_dir, avatar, data.source, data.dataset_dir, data.cache_dir,
                       train.dataset, train.checkpoint, evaluate.dataset, stream.source,
                       bench.dataset]
