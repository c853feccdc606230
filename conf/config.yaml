# Roundtable's primary config. Each group below is one registry kind (see framework/registry.py);
# `python -m framework.run --help` lists every option, third-party ones included.
defaults:
  - roundtable_schema
  - encoder: identity
  - task: inspect
  - _self_

hydra:
  run:
    # sub-second time: two runs started in the same second must not share a directory
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S.%f}_${hydra.job.override_dirname}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S.%f}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    config:
      override_dirname:
        exclude_keys: [task]
