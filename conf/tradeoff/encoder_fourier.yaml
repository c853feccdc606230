# @package _global_
# Encoder axis: NeRF Fourier features (no table: small, slow per sample).
defaults:
  - override /encoder: fourier
encoder:
  num_frequencies: 10
