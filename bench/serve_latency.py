"""Glass-to-glass latency of ``task=serve`` in a real browser, tiled vs one track per seat.

Glass to glass here: the source frame's timestamp (when the clip's frame is due, or the camera's
frame was read) -> that frame decoded in headless Chromium. ``serve.marker=true`` burns each
frame's number into its views; the page reads it back in ``requestVideoFrameCallback`` (decoded
= the frame's last packet received + its decode time) and looks up the source timestamp the
data channel carried for that number (framework/inference/table.html). The server's own
"source to views" (detect + pose + render, queueing included) comes along, so the rest is
encode + transport + decode. With one track per seat a frame counts as decoded when every
seat's track has it. Both layouts run one after the other in the same call, so they meet the
same machine; the tests' browser machinery (tests/browser.py) starts the server and Chromium.

``--web-package`` (the checkpoint's bake exported with ``task=export export.format=web``) adds
the *code path* row: the package re-signed by two fresh owners, ``sender`` and ``viewer``
(their consent records keep the package's own source clip), is the table of ``task=serve
serve.relay=true``; the sender is task=join's (framework/inference/web/sender.py: the live
path without the render on the clip, paced at its frame rate, the newest frame estimated, a
frame replaced meanwhile dropped) and sends each code through the relay; the page, joined as
``viewer``, verifies and draws it (WebGL2; ``window.roundtable.glass``). Glass to glass there:
the source frame's timestamp -> the page's draw of that code finished, stamped after a pixel
read (which waits for the draw; ``gl.finish`` may return before it); "server" is the sender's
source -> code sent, the rest relay + verify + draw. Its "fps" is the page's drawn codes per
second (``window.roundtable.fps``), beside the codes sent per second. Headless Chromium draws
in SwiftShader on the CPU: the floor of the code path, not its goal.

    python bench/serve_latency.py --checkpoint run/train/checkpoint.pt        # 224², seats 2,3
    python bench/serve_latency.py --checkpoint ckpt.pt --frames 200 --views 1,2,3,4,5
    python bench/serve_latency.py --checkpoint ckpt.pt --source ../shared/data/single_face.mp4
    python bench/serve_latency.py --checkpoint ckpt.pt --web-package <export run>/web --size 64

``--source`` omitted streams the synthetic clip (the checkpoint must then be trained on the
synthetic head, as ``python -m framework.run`` does). Prints a table; writes
``serve_latency.json`` (per frame values, the machine and its load) and ``serve_latency.png``
(the distributions) into ``--out`` (default: ``outputs/<date>/<time>_serve_latency`` under
the working directory, as the tasks' run folders are).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the tests' browser machinery

from tests.browser import ServeProcess, chromium, page_until  # noqa: E402

#: matched frames skipped at the start (the connection and the jitter buffer settling)
WARM_UP = 10
#: the code path's first draws skipped (the shader's first use)
CODE_WARM_UP = 2


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measure(args, tiled: bool, out: Path) -> dict:
    """One server + one page: the first ``args.frames`` frames decoded after the warm-up."""
    overrides = [f"avatar={args.checkpoint}", f"stream.size={args.size}",
                 f"stream.views=[{args.views}]", "serve.marker=true", f"serve.tiled={tiled}"]
    overrides += [f"stream.source={args.source}"] if args.source else []
    served = ServeProcess(overrides + args.override, out)
    tracks = 1 if tiled else len(args.views.split(","))
    need = WARM_UP + args.frames
    try:
        url = served.url(timeout=600)
        print(f"{'tiled' if tiled else 'per seat'}: {url}, measuring {args.frames} frames ...",
              file=sys.stderr, flush=True)
        with chromium(viewport=(1280, 720)) as context:
            page = context.new_page()
            page.goto(url)
            page_until(page, "() => window.roundtable.state === 'connected'", "the connection")
            seq = "() => window.roundtable.last ? window.roundtable.last.seq : 0"
            cpu0, t0, seq0 = cpu_seconds(served.proc.pid), time.monotonic(), page.evaluate(seq)
            page_until(page, f"""() => {{
                const n = new Map();
                for (const g of window.roundtable.glass) n.set(g.seq, (n.get(g.seq) || 0) + 1);
                return [...n.values()].filter(c => c === {tracks}).length >= {need}; }}""",
                       f"{need} frames decoded on every track", timeout=args.timeout)
            cpu1, t1, seq1 = cpu_seconds(served.proc.pid), time.monotonic(), page.evaluate(seq)
            glass = page.evaluate("() => window.roundtable.glass")
            dropped = page.evaluate("() => window.roundtable.last.dropped")
        served.interrupt()
    finally:
        served.close()
    per_seq = {}
    for g in glass:
        per_seq.setdefault(g["seq"], []).append(g)
    frames = [(seq, max(e["ms"] for e in entries), entries[0]["server_ms"])
              for seq, entries in sorted(per_seq.items()) if len(entries) == tracks]
    frames = frames[WARM_UP:WARM_UP + args.frames]
    seqs = [f[0] for f in frames]
    g2g = np.array([f[1] for f in frames])
    server = np.array([f[2] for f in frames])
    return {"layout": "tiled" if tiled else "per seat", "tracks": tracks,
            "server_what": "source to views (server)",
            "frames": len(frames), "seqs": seqs, "glass_ms": g2g.tolist(),
            "server_ms": server.tolist(),
            "published_fps": (seq1 - seq0) / (t1 - t0), "dropped_at_source": dropped,
            "server_cpu_ms_per_frame": 1000 * (cpu1 - cpu0) / max(1, seq1 - seq0),
            "wall_s": t1 - t0}


def code_table(package: Path, clip, root: Path) -> dict:
    """``package`` re-signed by two fresh owners, ``sender`` and ``viewer``, as a table folder
    at ``root``; their private keys. The consent records name the clip the package's own
    record names (a signed package), else ``clip`` (the streamed file)."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from framework.inference.web.package import read_package, write_package
    from framework.inference.web.provenance import consent_record

    read = read_package(package)
    source = (read.manifest.get("consent") or {}).get("source_sha256")
    if source is None and not (clip and Path(clip).is_file()):
        raise SystemExit(f"--web-package {package} is unsigned and --source is not a clip: "
                         "nothing names the clip its consent record must")
    manifest = {k: v for k, v in read.manifest.items() if k not in ("consent", "files")}
    keys = {name: Ed25519PrivateKey.generate() for name in ("sender", "viewer")}
    for name, key in keys.items():
        write_package({**manifest, "consent": consent_record(key, name, clip,
                                                             source_sha256=source)},
                      dict(read.arrays), root / name, key.sign)
    return keys


def measure_codes(args, out: Path) -> dict:
    """The code path (module docstring): the first ``args.code_frames`` draws after the
    warm-up."""
    import asyncio
    import threading

    from bench.web_table import clip_runner
    from framework.inference.web.sender import CodeSender, fetch_call
    from framework.inference.webrtc import paced

    keys = code_table(Path(args.web_package), args.source, out / "table")
    overrides = [f"avatar={args.checkpoint}", f"stream.size={args.size}",
                 f"serve.web_package={out / 'table'}", "serve.relay=true"]
    overrides += [f"stream.source={args.source}"] if args.source else []
    served = ServeProcess(overrides + args.override, out / "run")
    clip, runner, fps = clip_runner(args.checkpoint, args.source, 1_000_000)
    sender = CodeSender(runner, "sender", keys["sender"])
    loop, stop = asyncio.new_event_loop(), threading.Event()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    need = CODE_WARM_UP + args.code_frames

    def run(coro):
        return asyncio.run_coroutine_threadsafe(coro, loop).result(120)

    def feed():
        for arrival in paced(clip, False, True, 1.0 / fps, stop, time.monotonic()):
            sender.offer(arrival)

    try:
        url = served.url(timeout=600)
        print(f"code path: {url}avatar, measuring {args.code_frames} draws ...",
              file=sys.stderr, flush=True)
        with chromium(viewport=(1280, 720)) as context:
            page = context.new_page()
            page.goto(f"{url}avatar?me=viewer")
            page_until(page, "() => window.roundtable.relay || window.roundtable.error",
                       "the page joining the relay")
            if page.evaluate("() => window.roundtable.error"):
                raise SystemExit(f"code path: {page.evaluate('() => window.roundtable.error')}")
            run(sender.join(url, *run(fetch_call(url, "the bench's sender"))))
            page_until(page, "() => window.roundtable.seats[0].stream", "the sender's grant")
            feeder = threading.Thread(target=feed)
            cpu0, t0 = cpu_seconds(served.proc.pid), time.monotonic()
            feeder.start()
            page_until(page, f"() => window.roundtable.glass.length >= {need}",
                       f"{need} codes drawn", timeout=args.timeout)
            cpu1, t1 = cpu_seconds(served.proc.pid), time.monotonic()
            glass = page.evaluate("() => window.roundtable.glass")
            drawn_fps = page.evaluate("() => window.roundtable.fps")
            last_ms = page.evaluate("() => window.roundtable.lastMs")
            stop.set()
            feeder.join()
            run(sender.close())
        served.interrupt()
    finally:
        stop.set()
        served.close()
        loop.call_soon_threadsafe(loop.stop)
    frames = [g for g in glass if g["frame"] in sender.sent][CODE_WARM_UP:need]
    count = len(sender.sent)
    return {"layout": "code path", "tracks": 1, "server_what": "source to code sent (sender)",
            "frames": len(frames), "seqs": [g["frame"] for g in frames],
            "glass_ms": [g["ms"] for g in frames],
            "server_ms": [sender.sent[g["frame"]] for g in frames],
            "published_fps": count / (t1 - t0), "drawn_fps": drawn_fps,
            "last_draw_ms": last_ms, "dropped_at_source": sender.dropped,
            "codes_sent": count, "server_cpu_ms_per_frame": 1000 * (cpu1 - cpu0) / max(1, count),
            "wall_s": t1 - t0}


def summary(run: dict) -> dict:
    g2g, server = np.array(run["glass_ms"]), np.array(run["server_ms"])
    rest = g2g - server
    return {"glass_p50": np.percentile(g2g, 50), "glass_p95": np.percentile(g2g, 95),
            "glass_mean": g2g.mean(), "server_p50": np.percentile(server, 50),
            "server_p95": np.percentile(server, 95), "rest_p50": np.percentile(rest, 50),
            "rest_p95": np.percentile(rest, 95)}


def plot(runs, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for run in runs:
        values = np.sort(run["glass_ms"])
        ax.plot(values, np.arange(1, len(values) + 1) / len(values),
                label=f"{run['layout']}: glass to glass")
        server = np.sort(run["server_ms"])
        ax.plot(server, np.arange(1, len(server) + 1) / len(server), "--",
                label=f"{run['layout']}: {run['server_what']}")
    ax.set_xlabel("ms")
    ax.set_ylabel("share of frames")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--source", help="a clip or camera index (default: the synthetic clip)")
    parser.add_argument("--size", type=int, default=224, help="side of each seat view")
    parser.add_argument("--views", default="2,3", help="seats to send, e.g. 1,2,3,4,5")
    parser.add_argument("--frames", type=int, default=100, help="frames measured per layout")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per layout")
    parser.add_argument("--layouts", default="tiled,per-seat")
    parser.add_argument("--web-package", help="the checkpoint's web package: adds the code path")
    parser.add_argument("--code-frames", type=int, default=20,
                        help="code-path draws measured (SwiftShader draws a 224² view in s)")
    parser.add_argument("--out", type=Path, default=Path("outputs") / time.strftime(
        "%Y-%m-%d") / time.strftime("%H-%M-%S_serve_latency"),
                        help="folder of the results (default: the outputs folder)")
    parser.add_argument("override", nargs="*", help="more task=serve overrides (key=value)")
    args = parser.parse_args()
    load, started = os.getloadavg(), time.strftime("%Y-%m-%d %H:%M", time.gmtime())
    runs = []
    with tempfile.TemporaryDirectory(prefix="serve-latency-") as tmp:
        for layout in [name for name in args.layouts.split(",") if name]:  # "": codes only
            runs.append(measure(args, layout == "tiled", Path(tmp) / layout))
        if args.web_package:
            runs.append(measure_codes(args, Path(tmp) / "codes"))
    head = (f"{'layout':<10}{'frames':>7}{'g2g p50':>9}{'g2g p95':>9}{'server p50':>11}"
            f"{'rest p50':>9}{'rest p95':>9}{'fps':>6}{'drawn':>6}{'cpu ms/f':>9}")
    print(head)
    print("-" * len(head))
    for run in runs:
        s = run["summary"] = summary(run)
        print(f"{run['layout']:<10}{run['frames']:>7}{s['glass_p50']:9.1f}{s['glass_p95']:9.1f}"
              f"{s['server_p50']:11.1f}{s['rest_p50']:9.1f}{s['rest_p95']:9.1f}"
              f"{run['published_fps']:6.1f}{run.get('drawn_fps', float('nan')):6.2f}"
              f"{run['server_cpu_ms_per_frame']:9.1f}")
    print("g2g: source frame -> decoded in Chromium; server: source -> views rendered; rest: "
          "encode + transport + decode; cpu: the server process per published frame")
    if args.web_package:
        print("code path: g2g: source frame -> its code drawn on the page (WebGL2, after a "
              "pixel read); server: source -> code sent (the sender's detect + pose); rest: "
              "relay + verify + draw, waiting for the previous draw included; fps: codes sent "
              "per second; drawn: codes drawn per second on the page; cpu: the server (relay) "
              "per code sent")
    meta = {"date_utc": started,
            "machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                       f"Python {platform.python_version()}",
            "load_average_at_start": load, "load_average_at_end": os.getloadavg(),
            "checkpoint": str(args.checkpoint), "source": args.source or "synthetic clip",
            "size": args.size, "views": args.views, "overrides": args.override,
            "web_package": args.web_package}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "serve_latency.json").write_text(json.dumps({"meta": meta, "runs": runs},
                                                            indent=1, default=float))
    plot(runs, args.out / "serve_latency.png",
         f"task=serve glass to glass, {args.size}² seats {args.views}, {meta['date_utc']} UTC,"
         f" load {load[0]:.1f}")
    print(f"wrote {args.out / 'serve_latency.json'} and serve_latency.png "
          f"(load average {load[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end)")


if __name__ == "__main__":
    main()
