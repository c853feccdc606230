# Instant-NGP's own sizes (16 levels x 2 features, 2^19 table, finest 2048): GPU-sized.
defaults:
  - /schema/encoder/hash@_here_
  - _self_
num_levels: 16
log2_table_size: 19
max_resolution: 2048
