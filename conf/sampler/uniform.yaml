# N equal intervals per ray inside the scene box. Schema: plugins/samplers/uniform.py
defaults:
  - /schema/sampler/uniform@_here_
  - _self_
