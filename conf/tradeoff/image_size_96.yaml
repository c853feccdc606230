# @package _global_
# Image-size axis: 96x96 crops (train and render).
data:
  image_size: 96
