# Clip -> landmarks -> face model -> pose -> SVD correction -> masks -> crops -> dataset.
# Schema: framework/data/capture.py (CaptureOptions)
defaults:
  - /schema/task/preprocess@_here_
  - _self_
