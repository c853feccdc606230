# One-blob soft one-hot of bounded scalars (expression, time). Schema: plugins/encoders/oneblob.py
defaults:
  - /schema/encoder/oneblob@_here_
  - _self_
