"""``task=render``: novel views of a trained avatar — round-table seats, a turntable, a path.

Outputs (in the run directory): ``seats.png`` (every other seat's view side by side) and one PNG
per seat, ``turntable.mp4``, ``path.mp4`` for a camera-path file, and ``interpolation.mp4``
(seat views while the expression moves between frames) when ``render.interpolate_frames`` is set.
"""

from __future__ import annotations

from pathlib import Path

from framework.core.contracts import Task
from framework.core.registry import register


@register("task", "render")
class RenderTask(Task):
    """Render the seats of a virtual round table, a turntable and optional paths to PNG/MP4."""

    def check(self, cfg, output_dir):
        from framework.inference.render_outputs import check_render_size

        check_render_size(cfg)

    def run(self, cfg, output_dir):
        from framework.inference.loading import avatar_path, load_for_inference
        from framework.inference.render_outputs import render_all

        avatar, renderer = load_for_inference(avatar_path(cfg), cfg)
        return render_all(avatar, renderer, cfg.render, Path(output_dir))
