# 3-D Gaussians bound to the clip's face mesh, plus free splats moved by the deformer;
# rasterised (framework/rendering/splatting.py), so no encoder or sampler is built for it.
# Schema: plugins/fields/gaussians.py.
defaults:
  - /schema/field/gaussians@_here_
  - _self_
