"""``task=stream``: the live path on a video file, an image folder, a camera or a synthetic clip.

Per frame: landmarks (MediaPipe on LiteRT; the synthetic landmark source for a synthetic clip)
-> ``pose=landmark`` with the checkpoint's face model -> raw code -> normalised code and head
pose -> the round table's seat views (framework/inference/live.py). Writes ``stream.mp4`` (input | views),
``stream_frames.json`` (per-frame status and stage ms) and the latency percentiles (metrics.json),
and prints the latency table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict

from framework.core.contracts import Task
from framework.core.registry import register


@register("task", "stream")
class StreamTask(Task):
    """Stream a clip or camera through landmarks -> pose -> code -> seat views, as if live."""

    def run(self, cfg, output_dir) -> Dict[str, float]:
        from omegaconf import OmegaConf

        from framework.inference.loading import avatar_path, load_for_inference
        from framework.inference.live import open_source

        opts = OmegaConf.to_object(cfg.stream)
        checkpoint = avatar_path(cfg)
        avatar, renderer = load_for_inference(checkpoint, cfg)
        frames, detector, intrinsics, live, fps = open_source(cfg, opts, avatar.code_source)
        return stream(avatar, renderer, cfg, opts, frames, detector, intrinsics, live, fps,
                      Path(output_dir))


def stream(avatar, renderer, cfg, opts, frames, detector, intrinsics, live_camera, fps,
           output_dir):
    from framework.data.video_writer import write_mp4
    from framework.inference.live import live_runner, write_frame_log
    from framework.inference.window import shown

    runner = live_runner(avatar, renderer, cfg, opts, detector, intrinsics, live_camera)
    print(f"stream: renderer {renderer.active}")
    outputs = shown(runner.run(frames), opts.window)
    if opts.write_video:
        write_mp4(output_dir / "stream.mp4", outputs, fps)
    else:
        for _ in outputs:
            pass
    stats = runner.stats
    write_frame_log(stats, output_dir / "stream_frames.json")
    print(stats.table())
    if opts.write_video:
        print(f"stream: {output_dir / 'stream.mp4'}")
    return stats.summary()
