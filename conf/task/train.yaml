# Train an avatar: python -m framework.run task=train train.dataset=<dir from task=preprocess>
defaults:
  - /schema/task/train@_here_
  - _self_
