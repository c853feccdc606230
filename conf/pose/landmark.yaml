# Live pose: PnP on stable landmarks + closed-form expression code. Schema: plugins/pose/landmark.py
defaults:
  - /schema/pose/landmark@_here_
  - _self_
