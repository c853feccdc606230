# NeRF Fourier features gamma(x) with optional coarse-to-fine window. Schema: plugins/encoders/fourier.py
defaults:
  - /schema/encoder/fourier@_here_
  - _self_
