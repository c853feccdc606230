"""``task=serve``: sit at the round table in the browser, live, over WebRTC.

The live source (``stream.source``: a clip, replayed, or a camera index; null: the synthetic
clip of ``data``) drives the real ``LiveStream`` frame by frame (detect -> pose -> render,
framework/inference/live.py); each seat's view goes to the page as video (``serve.tiled``: one
track with the seats side by side, else one track per seat) and a data channel carries the
per-stage ms that the page shows (framework/inference/webrtc.py). What is streamed is
``avatar`` and ``stream.*`` (source, ``views``, ``size``, ``own_view``, ``head_motion``); the door
is ``serve.*`` (host, port, ``max_peers``, ``idle_timeout_s``); ``serve.web_package`` and
``serve.relay`` add the code path on the same app (framework/inference/web/server.py), and
``serve.me`` sends the host's own codes into that call from the same source (checked against
the roster before the avatar loads; framework/inference/web/sender.py). Every URL a
participant opens is printed at start. Serves until Ctrl-C; writes ``stream_frames.json`` like task=stream. Metric keys: task=stream's over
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
        from framework.inference.live import (landmark_detector, live_pose_fields,
                                              live_runner, open_source, write_frame_log)
        from framework.inference.web.provenance import load_key
        from framework.inference.web.server import (call_routes, participant_urls,
                                                    read_table, roster_of)
        from framework.kernels.warp_runtime import shutdown_pool

        webrtc = import_extra("framework.inference.webrtc", "task=serve")
        sender = import_extra("framework.inference.web.sender", "task=serve")
        before = set(threading.enumerate())
        opts, door = OmegaConf.to_object(cfg.stream), OmegaConf.to_object(cfg.serve)
        marker = webrtc.marker_for(opts.size) if door.marker else None
        # the browser path's page, packages (checked first) and, with serve.relay, its relay
        guests = read_table(door.web_package) if door.web_package is not None else []
        key = load_key(door.key) if door.me is not None else None
        if key is not None:
            sender.check_owner(roster_of(guests), door.me, key, "serve.me")
        routes = call_routes(guests, door.relay, opts.size, cfg.render,
                             pose=live_pose_fields(cfg))
        avatar, renderer = load_for_inference(avatar_path(cfg), cfg)
        frames, detector, intrinsics, live_camera, fps = open_source(cfg, opts,
                                                                     avatar.code_source)
        runner = live_runner(avatar, renderer, cfg, opts, detector, intrinsics, live_camera)
        codes = None
        if key is not None:  # its own detector: the render thread's is not shared
            mine = detector if opts.source is None else landmark_detector(opts,
                                                                          avatar.code_source)
            codes = sender.CodeSender(live_runner(avatar, renderer, cfg, opts, mine,
                                                  intrinsics, live_camera), door.me, key)
            routes = with_sender(routes, codes)
        pipeline = webrtc.Pipeline(runner, frames, live_camera, door.loop, fps, marker,
                                   tap=codes.offer if codes else None)
        pipeline.warm_up()
        token = token_for(door.host)
        table = webrtc.table_for(door, opts, cfg.render.seats, marker, token, routes)

        def announce(url: str) -> None:
            if token:
                print(f"serve: listening on {door.host}: only with the token in this URL")
            print(f"serve: {url}  (Ctrl-C stops)", flush=True)
            for line in participant_urls(url, guests, door.relay, door.me):
                print(f"serve: {line}", flush=True)
            if codes is not None:  # the host joins its own call as any participant does
                asyncio.get_running_loop().create_task(
                    _send_mine(sender, codes, own_url(door.host, url)))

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
        sent = {"codes_sent": len(codes.sent)} if codes is not None else {}
        return {**runner.stats.summary(), "peers_served": table.served,
                "peers_closed_at_stop": closed, "threads_left": len(left), **sent}


def own_url(host: str, url: str) -> str:
    """The announced ``url`` as the host itself reaches it (a wildcard bind: loopback)."""
    from urllib.parse import urlsplit, urlunsplit

    if host not in ("0.0.0.0", "::"):
        return url
    parts = urlsplit(url)
    local = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
    return urlunsplit(parts._replace(netloc=f"{local}:{parts.port}"))


async def _send_mine(sender, codes, url: str) -> None:
    """serve.me: join the call on this server and send the host's codes; a failure is one
    line and the call goes on without them."""
    from framework.core.errors import InputError

    try:
        call, roster = await sender.fetch_call(url, "serve.me")
        await codes.join(url, call, roster)
        print(f"serve: sending {codes.name}'s codes into {call}", flush=True)
    except InputError as err:
        print(f"roundtable: error: {err}", flush=True)


def with_sender(routes, codes):
    """``routes`` plus leaving the call when the app shuts down (before the loop ends)."""

    def add(app) -> None:
        routes(app)

        async def leave(_):
            await codes.close()

        app.on_shutdown.append(leave)

    return add
