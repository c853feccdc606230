# @package _global_
# Longer training at the full 224x224 crop with the large hash grid (an hour on 2 CPU cores;
# minutes on a GPU).
defaults:
  - override /encoder: hash_large
data:
  image_size: 224
train:
  steps: 20000
  max_seconds: 3600
  batch_rays: 4096
  val_every: 1000
  checkpoint_every: 1000
evaluate:
  max_frames: 0
  max_novel_views: 0
render:
  size: 224
  turntable_frames: 60
