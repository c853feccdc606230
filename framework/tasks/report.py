"""``task=report sweep_dir=<multirun dir>``: the speed/accuracy frontier of a sweep.

``report.md``/``.csv``/``.json`` and ``frontier.png`` (and ``bench_table.md`` for bench jobs) of
every job of a Hydra multirun directory, by ``framework/inference/sweep_report.py``;
``task.retime_rounds=N`` re-times the trained jobs' checkpoints side by side first.
``hydra.callbacks.report`` (:class:`ReportCallback`, set by the sweep configs in
``conf/experiment/``) writes the same report into ``<sweep dir>/report`` when a sweep ends.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import OmegaConf

from framework.core.contracts import Task
from framework.core.errors import ConfigError, RoundtableError
from framework.core.registry import register
from framework.inference.sweep_report import ReportOptions, write_report


@register("task", "report")
class ReportTask(Task):
    """Collect a sweep's jobs: Markdown/CSV table, quality-vs-cost plot with its Pareto front."""

    Config = ReportOptions

    def run(self, cfg, output_dir):
        if not cfg.get("sweep_dir"):
            raise ConfigError("task=report needs sweep_dir=<multirun directory>")
        return write_report(cfg.sweep_dir, output_dir, self.cfg)


class ReportCallback(Callback):
    """Hydra callback: when a multirun ends, write its report into ``<sweep dir>/report``;
    takes :class:`ReportOptions`' fields (``quality``, ``cost``, ``retime_rounds``, ...)."""

    def __init__(self, **options: Any):
        plain = {k: OmegaConf.to_object(v) if OmegaConf.is_config(v) else v
                 for k, v in options.items()}  # Hydra passes lists as ListConfig
        self.opts = ReportOptions(name="report", **plain)

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        try:
            write_report(sweep_dir, sweep_dir / "report", self.opts)
        except RoundtableError as err:  # a sweep whose jobs all failed still ends cleanly
            print(f"roundtable: report: {err}")
