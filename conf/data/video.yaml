# A real clip (data.source=<file | folder | camera index>). Schema: framework/data/video.py
defaults:
  - /schema/data/video@_here_
  - _self_
