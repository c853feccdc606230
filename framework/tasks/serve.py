"""``task=serve``: sit at the round table in the browser, live, over WebRTC.

The live source (``stream.source``: a clip, replayed, or a camera index; null: the synthetic
clip of ``data``) drives the real ``LiveStream`` frame by frame (detect -> pose -> render,
framework/inference/live.py); each seat's view goes to the page as video (``serve.tiled``: one
track with the seats side by side, else one track per seat) and a data channel carries the
per-stage ms that the page shows (framework/inference/webrtc.py). What is streamed is
``avatar`` and ``stream.*`` (source, ``views``, ``size``, ``own_view``, ``head_motion``); the door
is ``serve.*`` (host, port, ``max_peers``, ``idle_timeout_s``); ``serve.web_package`` and
``serve.relay`` add the code path on the same app (framework/inference/web/server.py). Serves
until Ctrl-C; writes ``stream_frames.json`` like task=stream. Metric keys: task=stream's over
the served frames, and ``peers_served``, ``peers_closed_at_stop``, ``threads_left`` (0 after a
clean stop).
"""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path
from typing import Dict

from framework.core.contracts import Task
from framework.core.extras import import_extra
from framework.core.registry import register


@register("task", "serve")
class ServeTask(Task):
    """Serve the live round table to browsers over WebRTC until Ctrl-C."""

    def run(self, cfg, output_dir) -> Dict[str, float]:
        from omegaconf import OmegaConf

        from framework.inference.access import token_for
        from framework.inference.loading import avatar_path, load_for_inference
        from framework.inference.live import (live_pose_fields, live_runner, open_source,
                                              write_frame_log)
        from framework.inference.web.server import call_routes
        from framework.kernels.warp_runtime import shutdown_pool

        webrtc = import_extra("framework.inference.webrtc", "task=serve")
        before = set(threading.enumerate())
        opts, door = OmegaConf.to_object(cfg.stream), OmegaConf.to_object(cfg.serve)
        marker = webrtc.marker_for(opts.size) if door.marker else None
        # the browser path's page, packages (checked first) and, with serve.relay, its relay
        routes = call_routes(door.web_package, door.relay, opts.size, cfg.render,
                             pose=live_pose_fields(cfg))
        avatar, renderer = load_for_inference(avatar_path(cfg), cfg)
        frames, detector, intrinsics, live_camera, fps = open_source(cfg, opts,
                                                                     avatar.code_source)
        runner = live_runner(avatar, renderer, cfg, opts, detector, intrinsics, live_camera)
        pipeline = webrtc.Pipeline(runner, frames, live_camera, door.loop, fps, marker)
        pipeline.warm_up()
        token = token_for(door.host)
        table = webrtc.table_for(door, opts, cfg.render.seats, marker, token, routes)

        def announce(url: str) -> None:
            if token:
                print(f"serve: listening on {door.host}: only with the token in this URL")
            print(f"serve: {url}  (Ctrl-C stops)", flush=True)

        with webrtc.media_on(door.host):
            closed = asyncio.run(webrtc.serve(pipeline, table, door.host, door.port, announce))
        if pipeline.error is not None:
            raise pipeline.error
        shutdown_pool()  # the Warp kernels' CPU workers, started by the first render
        left = [t.name for t in threading.enumerate() if t not in before]
        write_frame_log(runner.stats, Path(output_dir) / "stream_frames.json")
        if runner.stats.frames:
            print(runner.stats.table())
        print(f"serve: stopped; closed {closed} peer(s), {len(left)} thread(s) left"
              + (f": {', '.join(left)}" if left else ""))
        return {**runner.stats.summary(), "peers_served": table.served,
                "peers_closed_at_stop": closed, "threads_left": len(left)}
