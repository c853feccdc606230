"""``task=join``: join a running call (``task=serve serve.relay=true``) with this machine's camera.

The live path without the render (``stream.source``: a camera index or a clip, replayed with
``join.loop``; detect -> pose -> code of ``avatar``) sends this participant's codes to the
call at ``join.url`` as ``join.me``, proven with the owner key ``join.key``
(framework/inference/web/sender.py). The name and key are checked against the call's roster
before the avatar loads. The others are seen on the page ``task=serve`` printed for this
participant (``/avatar?me=<join.me>``). Sends until Ctrl-C; metric keys ``codes_sent``,
``dropped_at_source``.
"""

from __future__ import annotations

import asyncio
import threading
import time

from framework.core.contracts import Task
from framework.core.errors import ConfigError
from framework.core.extras import import_extra
from framework.core.registry import register


@register("task", "join")
class JoinTask(Task):
    """Send this participant's codes into a running call until Ctrl-C."""

    def check(self, cfg, output_dir):
        missing = [k for k in ("url", "me", "key") if cfg.join[k] is None]
        if missing:
            raise ConfigError(f"task=join needs {', '.join(f'join.{k}=' for k in missing)} "
                              "(the URL task=serve printed, your name at the table, the key "
                              "that signed your package)")

    def run(self, cfg, output_dir):
        from omegaconf import OmegaConf

        from framework.inference.loading import avatar_path, load_for_inference
        from framework.inference.live import live_runner, open_source
        from framework.inference.web.provenance import load_key

        sender = import_extra("framework.inference.web.sender", "task=join")
        webrtc = import_extra("framework.inference.webrtc", "task=join")
        opts, join = OmegaConf.to_object(cfg.stream), OmegaConf.to_object(cfg.join)
        key = load_key(join.key)
        loop, stop = asyncio.new_event_loop(), threading.Event()
        thread = threading.Thread(target=loop.run_forever, name="roundtable-join")
        thread.start()
        codes = None

        def on_loop(coro):
            return asyncio.run_coroutine_threadsafe(coro, loop).result(120)

        try:
            call, roster = on_loop(sender.fetch_call(join.url, "join.url"))
            sender.check_owner(roster, join.me, key, "join.me")
            avatar, renderer = load_for_inference(avatar_path(cfg), cfg)
            frames, detector, intrinsics, live_camera, fps = open_source(cfg, opts,
                                                                         avatar.code_source)
            codes = sender.CodeSender(live_runner(avatar, renderer, cfg, opts, detector,
                                                  intrinsics, live_camera), join.me, key)
            on_loop(codes.join(join.url, call, roster))
            base, query = sender.split_url(join.url)
            print(f"join: sending {join.me}'s codes into {call}; see the table at "
                  f"{base}/avatar{query or '?'}{'&' if query else ''}me={join.me}  "
                  "(Ctrl-C stops)", flush=True)
            try:
                for arrival in webrtc.paced(frames, live_camera, join.loop, 1.0 / fps, stop,
                                            time.monotonic()):
                    codes.offer(arrival)
            except KeyboardInterrupt:  # the way out of a call
                pass
        finally:
            if codes is not None:
                on_loop(codes.close())
            loop.call_soon_threadsafe(loop.stop)
            thread.join()
            loop.close()
        print(f"join: left the call; {len(codes.sent)} codes sent, {codes.dropped} frames "
              "dropped at the source")
        return {"codes_sent": len(codes.sent), "dropped_at_source": codes.dropped}
