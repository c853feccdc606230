# @package _global_
# The default: the main job finishes in a few minutes on 2 CPU cores.
data:
  image_size: 64
train:
  steps: 2000
  max_seconds: 180
  batch_rays: 1024
  val_every: 250
  checkpoint_every: 250
evaluate:
  max_frames: 6
  max_novel_views: 10
render:
  size: 64
  turntable_frames: 16
