"""``task=bench``: where a frame's time goes, by the categories of the thesis' Table 4.1.

Renders ``bench.frames`` views of ``avatar`` (or, without one, of an untrained graph
built from the config) with the profiler on, and prints and writes (``bench.json``) the ms per
category, samples per ray, rays per second, the timer overhead and the render path the
renderer took; the method is ``framework/inference/frame_profile.py``'s.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import OmegaConf

from framework.core.config import BenchConfig, device_of
from framework.core.contracts import Task
from framework.core.io import write_json
from framework.core.registry import register


@register("task", "bench")
class BenchTask(Task):
    """Time each Table-4.1 category of a frame (ms, share), samples/ray, rays/s, overhead."""

    def run(self, cfg, output_dir):
        from framework.inference.frame_profile import (bench, describe_components, format_table,
                                                       prepare)

        opts: BenchConfig = OmegaConf.to_object(cfg.bench)
        setup = prepare(cfg, opts, device_of(cfg))
        result = bench(setup, opts)
        label = describe_components(cfg) if not cfg.avatar else Path(cfg.avatar).name
        print(f"bench: {setup.description}")
        print(format_table({label: result}))
        renderer = setup.renderer
        write_json(Path(output_dir) / "bench.json", {
            "description": setup.description, "render_path": renderer.path,
            "skipped_paths": renderer.skipped, **result})
        return result
