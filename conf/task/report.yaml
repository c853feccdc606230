# Speed/accuracy report of a sweep: python -m framework.run task=report sweep_dir=<multirun dir>
# Writes report.md/.csv/.json, frontier.png (Pareto front), bench_table.md for bench jobs.
defaults:
  - /schema/task/report@_here_
  - _self_
