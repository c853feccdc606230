# @package _global_
# Encoder axis: a small hash grid (2^14 rows, 8 levels).
defaults:
  - override /encoder: hash
encoder:
  log2_table_size: 14
  num_levels: 8
  max_resolution: 256
