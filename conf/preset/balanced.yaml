# @package _global_
# The default: the schema's own defaults (framework/core/config.py, framework/data/schema.py),
# which are the main job's -- it finishes in a few minutes on 2 CPU cores. Named so that
# preset=fast / preset=quality have a default to override, and preset=balanced goes back to it.
