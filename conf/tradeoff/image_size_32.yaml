# @package _global_
# Image-size axis: 32x32 crops (train and render).
data:
  image_size: 32
