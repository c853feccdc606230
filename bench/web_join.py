"""A call of two browsers joined from their own cameras (issue 30): per frame MediaPipe's web
landmarker, the page's pose and code (page/sender.js, pose.js), the packets sent, and glass to
glass -- the fake camera frame's capture time to the other browser's draw of its code finished
(``window.roundtable.glass``) -- for a real-clip avatar in headless Chromium (SwiftShader: the
CPU floor).

Each participant's package is ``--avatar`` exported (``export_web``) and signed by a fresh key;
the page and the relay are the routes ``task=serve serve.relay=true`` mounts (server.py,
relay.py), on one loopback server; each Chromium's fake camera plays one clip's first
``--frames`` frames in a loop.

    python bench/web_join.py --avatar <field=gaussians run>/train/checkpoint.pt

Prints a table; writes ``web_join.json`` under ``--out``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the tests' browser machinery

from tests.browser import chromiums, page_until, write_y4m  # noqa: E402

NAMES = ("alice", "bob")


def parse_args(argv=None):
    shared = REPO.parent / "shared" / "data"
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--avatar", required=True, help="a checkpoint (Gaussian or baked)")
    p.add_argument("--clips", default=f"{shared / 'single_face.mp4'},{shared / 'carphone.mp4'}",
                   help="the two cameras' clips")
    p.add_argument("--frames", type=int, default=60, help="frames of each clip looped")
    p.add_argument("--seconds", type=float, default=20.0, help="how long the call runs")
    p.add_argument("--size", type=int, default=224, help="the seats' view size")
    p.add_argument("--out", default=str(REPO / "outputs" / "bench" / "web_join"))
    return p.parse_args(argv)


def main(argv=None) -> int:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from framework.core.config import RenderConfig
    from framework.data.video import read_frames
    from framework.inference.web.package import export_web
    from framework.inference.web.provenance import consent_record, public_hex
    from framework.inference.web.relay import Relay
    from framework.inference.web.server import page_cameras, serving
    from framework.rendering.avatar import load_avatar

    args = parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    avatar = load_avatar(args.avatar)
    keys = {name: Ed25519PrivateKey.generate() for name in NAMES}
    for name, key in keys.items():
        export_web(avatar, out / "table" / name, consent_record(key, name, args.avatar), key.sign)
        (out / f"{name}.pem").write_bytes(key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption()))
    cameras = [write_y4m([f.image for f in read_frames(clip, max_frames=args.frames)],
                         out / f"camera{i}.y4m") for i, clip in enumerate(args.clips.split(","))]
    roster = {name: public_hex(key) for name, key in keys.items()}
    relay = Relay("call-bench", roster, log=lambda line: None)
    config = {"call": "call-bench", "roster": roster, "headMotion": True,
              "cameras": page_cameras(list(NAMES), RenderConfig(), args.size),
              "pose": {"fov_deg": 60.0, "intrinsics": None, "expression_ridge": 0.1}}
    load = os.getloadavg()[0]
    loop = asyncio.new_event_loop()
    with serving(out / "table", page_config=config, app=relay.app(), loop=loop) as url, \
            chromiums(cameras) as contexts:
        pages = {}
        for name, context in zip(NAMES, contexts):
            page = pages[name] = context.new_page()
            page.goto(f"{url}?me={name}")
            page_until(page, "() => window.roundtable.sender && window.roundtable.relay", name)
            page.set_input_files("#key", str(out / f"{name}.pem"))
            page.click("#camera")
        for name, page in pages.items():
            page_until(page, "() => window.roundtable.sender.sent > 0 || window.roundtable"
                             ".sender.error", f"{name} sending", timeout=300)
        started = time.perf_counter()
        counts = {n: p.evaluate("() => window.roundtable.sender.sent") for n, p in pages.items()}
        time.sleep(args.seconds)
        rows = {}
        for name, page in pages.items():
            state = page.evaluate("""() => ({stats: window.roundtable.senderObject.stats,
                sent: window.roundtable.sender.sent, error: window.roundtable.sender.error,
                glass: window.roundtable.glass, renderer: window.roundtable.renderer})""")
            elapsed = time.perf_counter() - started
            glass = [g["ms"] for g in state["glass"][2:]]  # the first draws: shader set-up
            rows[name] = {
                "error": state["error"], "renderer": state["renderer"],
                "landmarker_ms_median": float(np.median(state["stats"]["landmarkerMs"][5:])),
                "pose_ms_median": float(np.median(state["stats"]["poseMs"][5:])),
                "packets_per_s": (state["sent"] - counts[name]) / elapsed,
                "no_face_frames": state["stats"]["noFace"],
                "drawn": len(state["glass"]),
                "glass_ms_p50": float(np.median(glass)) if glass else None,
                "glass_ms_p95": float(np.percentile(glass, 95)) if glass else None}
        asyncio.run_coroutine_threadsafe(relay.close(), loop).result(30)
    print(f"web_join: {args.size}x{args.size} seats, {args.seconds:.0f} s, load {load:.2f} "
          f"before; {rows[NAMES[0]]['renderer']}")
    print(f"{'sender':<8} {'landmarker ms':>14} {'pose ms':>8} {'packets/s':>10} "
          f"{'drawn':>6} {'glass p50':>10} {'p95':>7}")
    for name, r in rows.items():
        print(f"{name:<8} {r['landmarker_ms_median']:>14.1f} {r['pose_ms_median']:>8.1f} "
              f"{r['packets_per_s']:>10.1f} {r['drawn']:>6} {r['glass_ms_p50'] or float('nan'):>10.0f} "
              f"{r['glass_ms_p95'] or float('nan'):>7.0f}")
    result = {"args": vars(args), "load_before": load, "when": time.strftime(
        "%Y-%m-%d %H:%M:%S UTC", time.gmtime()), "cpus": os.cpu_count(), "rows": rows,
        "note": "a row's glass is what that page drew: the other participant's codes, from "
                "their camera frame's capture to this page's draw"}
    (out / "web_join.json").write_text(json.dumps(result, indent=1))
    print(f"web_join: wrote {out / 'web_join.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
