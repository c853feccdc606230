"""``task=view``: the interactive viewer of a trained avatar in the browser (viser).

Orbit and zoom, jump to each round-table seat (``render.*``), drive the expression with sliders
over the code's leading dimensions or scrub/play the training clip's codes; the page shows ms
per frame and samples per ray (framework/inference/viewer.py). Prints the URL and serves until
Ctrl-C. Metric keys: ``renders`` (images sent), ``tabs`` (browser tabs seen).
"""

from __future__ import annotations

import signal
import threading
from typing import Dict

from framework.core.contracts import Task
from framework.core.registry import register


@register("task", "view")
class ViewTask(Task):
    """Serve an interactive viewer of a checkpoint (viser) until Ctrl-C."""

    def run(self, cfg, output_dir) -> Dict[str, float]:
        from omegaconf import OmegaConf

        from framework.inference.access import is_loopback
        from framework.inference.loading import avatar_path, load_for_inference
        from framework.inference.viewer import Viewer, clip_codes
        from framework.core.extras import import_extra

        import_extra("viser", "task=view")
        opts = OmegaConf.to_object(cfg.view)
        avatar, renderer = load_for_inference(avatar_path(cfg), cfg)
        codes = clip_codes(avatar)
        if codes is None:
            print("view: the checkpoint's training dataset is not readable; no scrubber, "
                  "sliders only")
        viewer = Viewer(avatar, renderer, cfg.render, codes, opts)
        if not is_loopback(opts.host):
            print(f"view: listening on {opts.host}: the viewer has no access control, "
                  "anyone who can reach this port sees the avatar")
        print(f"view: {viewer.url}  (Ctrl-C stops)", flush=True)
        try:
            until_stopped()
        finally:
            viewer.stop()
        print(f"view: stopped after {viewer.renders} renders")
        return {"renders": viewer.renders, "tabs": viewer.tabs_seen}


def until_stopped() -> None:
    """Block until SIGINT (Ctrl-C) or SIGTERM. The handlers are installed here, not inherited:
    a server started in the background by a script gets SIGINT ignored, yet must still stop."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        while not stop.wait(1.0):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
