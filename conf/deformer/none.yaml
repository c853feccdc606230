# Identity (rigid scene, no parameters). Schema: plugins/deformers/none.py
defaults:
  - /schema/deformer/none@_here_
  - _self_
