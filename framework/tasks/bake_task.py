"""``task=bake``: a trained checkpoint -> a baked one (sparse grid + per-ray shading).

The output is a checkpoint whose field is ``baked`` (``framework/training/bake.py``): give it to
``avatar=`` of any other task like a trained one. Its visibility pruning renders as
``inference.*`` renders, from the training frames and from the seats of ``render.*``'s table.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from omegaconf import OmegaConf

from framework.geometry.cameras import table_seats
from framework.inference.loading import avatar_path
from framework.training.bake import bake_checkpoint
from framework.core.config import BakeConfig, device_of
from framework.core.contracts import Task
from framework.core.io import require_writable
from framework.core.registry import register


@register("task", "bake")
class BakeTask(Task):
    """Bake a trained avatar's canonical field into a sparse grid with deferred shading."""

    def check(self, cfg, output_dir):
        require_writable("bake.output", self._output(cfg, output_dir).parent)

    @staticmethod
    def _output(cfg, output_dir) -> Path:
        return Path(cfg.bake.output or Path(output_dir) / "baked.pt")

    def run(self, cfg, output_dir):
        opts: BakeConfig = OmegaConf.to_object(cfg.bake)
        output = self._output(cfg, output_dir)
        size = opts.prune_seat_size
        seats = [(K, c2h, size) for K, c2h in table_seats(cfg.render, size)]
        report = bake_checkpoint(avatar_path(cfg), output, opts,
                                 OmegaConf.to_object(cfg.inference), seats, seed=cfg.seed,
                                 device=device_of(cfg))
        print(f"bake: {report.cells} cells, {report.vertices} stored vertices, occupancy "
              f"{report.occupied_before} -> {report.occupied_after} cells, distillation "
              f"loss {report.loss_start:.5f} -> {report.loss_end:.5f} in {report.seconds:.1f} s; "
              f"wrote {output}")
        return {f"bake_{k}": float(v) for k, v in asdict(report).items()}
