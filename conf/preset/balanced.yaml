# @package _global_
# The default: the main job finishes in a few minutes on 2 CPU cores.
data:
  image_size: 64
train:
  # the 3-minute budget ends training; steps only caps it (a splat field makes ~20 steps a
  # second), and the learning rate's decay is set by lr_decay_steps, not by the cap
  steps: 20000
  lr_decay_steps: 2000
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
