"""``task=analyze``: what a scene needs, and a recommended preset that models only that.

On ``task.dataset`` (else ``train.dataset``) and optionally ``avatar``: the occupied
share of the scene box, the deformation the face model shows, the detail the images can
supervise and the code dimensions that vary (``framework/data/scene_analysis.py``). Writes
``analysis.json`` and ``preset/recommended.yaml``, which runs with
``python -m framework.run --config-dir <this run dir> preset=recommended`` (printed).
"""

from __future__ import annotations

from pathlib import Path

from framework.core.contracts import Task
from framework.core.errors import ConfigError
from framework.core.io import write_json, write_text
from framework.core.registry import register
from framework.data.scene_analysis import AnalysisOptions


@register("task", "analyze")
class AnalyzeTask(Task):
    """Occupied volume, deformation and code spread of a scene; writes a recommended preset."""

    Config = AnalysisOptions

    def run(self, cfg, output_dir):
        from framework.data.dataset import Dataset
        from framework.data.scene_analysis import (detail_analysis, motion_analysis,
                                                   occupancy_analysis, recommend)

        opts = self.cfg
        path = opts.dataset or cfg.train.dataset
        if not path:
            raise ConfigError("task=analyze needs task.dataset=<dataset dir> (or train.dataset)")
        dataset = Dataset.load(path)
        avatar = None
        if cfg.avatar:
            from framework.rendering.avatar import load_avatar

            avatar = load_avatar(cfg.avatar, "cpu")
        occupancy = occupancy_analysis(dataset, opts.resolution, opts.tolerance, avatar)
        motion = motion_analysis(dataset, opts.motion_mm, opts.code_mm, opts.max_node_resolution)
        detail = None
        if cfg.get("encoder") is not None:
            from framework.core import registry  # the configured grid's own level resolutions

            encoder = registry.build("encoder", cfg.encoder, where="encoder", in_dim=3)
            if encoder.resolutions is not None:
                detail = detail_analysis(dataset, encoder.resolutions)
        rec = recommend(occupancy, motion, opts.occupancy_below, detail)
        out = Path(output_dir)
        preset = out / "preset" / "recommended.yaml"
        write_text(preset, rec.yaml(str(dataset.root), opts.base_preset))
        command = f"python -m framework.run --config-dir {out.resolve()} preset=recommended"
        write_json(out / "analysis.json", {
            "dataset": str(dataset.root), "occupancy": occupancy, "motion": motion,
            "detail": detail,
            "recommendation": {"deformer": rec.deformer, "sampler": rec.sampler,
                               "node_resolution": rec.node_resolution, "reasons": rec.reasons,
                               "preset": str(preset), "command": command}})
        print("\n".join([f"analyze: {dataset.root}", *(f"  - {r}" for r in rec.reasons),
                         f"  recommended preset: {preset}", f"  use it: {command}"]))
        return {"occupied_fraction_hull": occupancy["occupied_fraction_hull"],
                "max_motion_mm": motion["max_motion_mm"],
                "moving_fraction": motion["moving_fraction"],
                "effective_code_dim": motion["effective_code_dim"]}

