# @package _global_
# Encoder axis: a larger hash grid (2^17 rows, 16 levels).
defaults:
  - override /encoder: hash
encoder:
  log2_table_size: 17
  num_levels: 16
  max_resolution: 512
