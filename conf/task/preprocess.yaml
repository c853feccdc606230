# Clip -> landmarks -> face model -> pose -> SVD correction -> masks -> crops -> dataset.
# Schema: framework/tasks/preprocess.py
defaults:
  - /schema/task/preprocess@_here_
  - _self_
