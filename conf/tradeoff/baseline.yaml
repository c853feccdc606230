# @package _global_
# The fast preset itself: the point every other variant changes one axis of.
