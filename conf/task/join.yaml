# Join a running call with this machine's camera (or a clip):
#   python -m framework.run task=join join.url=<the URL task=serve printed> join.me=<name> \
#       join.key=<your signing key> avatar=<your avatar> stream.source=0
defaults:
  - /schema/task/join@_here_
  - _self_
