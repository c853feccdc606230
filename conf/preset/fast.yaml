# @package _global_
# Smoke-test / sweep budget: small images, about a minute of training on 2 CPU cores.
# Presets touch only component-agnostic knobs, so any encoder/deformer/sampler can be swapped in.
data:
  image_size: 48
train:
  steps: 400
  max_seconds: 60
  batch_rays: 512
  val_every: 200
  checkpoint_every: 200
evaluate:
  max_frames: 3
  max_novel_views: 5
render:
  size: 64
  turntable_frames: 12
