# Gaussian random Fourier features (example third-party plugin).
defaults:
  - /schema/encoder/gaussian_fourier@_here_
  - _self_
