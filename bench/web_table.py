"""The relayed table from clips: the server's CPU per frame and bytes per frame per participant
for N participants (framework/inference/web/relay.py), the relay in its own process.

Each participant's codes come from the live path without the render (detect -> pose -> code,
``LiveStream.estimate``) run on ``--source`` (a clip; omitted: the synthetic clip the
checkpoint was trained on) once, then every participant replays them at ``--fps`` for
``--seconds``, starting at a different frame. Participants are Python peers that check every
packet as a page does (framework/inference/web/participant.py); the relay process's CPU time
(user + system, ``time.process_time``) over the sending window is divided by the table frames
sent (one packet from each participant per frame). Sender to receiver: each accepted packet's
sender time (wall clock) to its arrival at a receiver, through the relay (its bundling tick
included), all on this machine.

    python bench/web_table.py --checkpoint run/train/checkpoint.pt --participants 2,4,8

Prints a table; writes ``bench/results/web_table.json`` with the machine's load.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def clip_runner(checkpoint: str, source, frames: int):
    """The clip's frames (re-iterable), the ``LiveStream`` whose ``estimate`` is the live path
    without the render (what framework/inference/web/sender.py sends) and the clip's frame
    rate."""
    from omegaconf import open_dict

    from framework.inference.loading import load_for_inference
    from framework.inference.live import live_runner, open_source
    from tests.conftest import compose

    cfg = compose(["task=stream", f"avatar={checkpoint}", f"stream.max_frames={frames}"]
                  + ([f"stream.source={source}"] if source else ["data=synthetic"]))
    with open_dict(cfg):
        cfg.inference.kernels = "torch"
    avatar, renderer = load_for_inference(checkpoint, cfg)
    clip, detector, intrinsics, live, fps = open_source(cfg, cfg.stream, avatar.code_source)
    return clip, live_runner(avatar, renderer, cfg, cfg.stream, detector, intrinsics, live), fps


def clip_codes(checkpoint: str, source, frames: int):
    """``(poses [F, 6], codes [F, C])`` of the clip from the live path's estimate."""
    from framework.inference.web.sender import pose_vector

    clip, runner, _ = clip_runner(checkpoint, source, frames)
    found = [e for e in map(runner.estimate, clip) if e is not None]
    if not found:
        raise SystemExit(f"no face found in {source or 'the synthetic clip'}")
    return (np.array([pose_vector(head) for head, _, _ in found], np.float32),
            np.array([code.numpy() for _, code, _ in found], np.float32))


def relay_process(call, roster, conn):
    """The relay alone in this process; reports its port, then its CPU seconds on request."""
    from aiohttp import web

    from framework.inference.web.relay import Relay

    async def main():
        relay = Relay(call, roster, log=lambda line: None)
        runner = web.AppRunner(relay.app(), access_log=None)
        await runner.setup()
        await web.TCPSite(runner, "127.0.0.1", 0).start()
        conn.send(runner.addresses[0][1])
        loop = asyncio.get_running_loop()
        while True:
            message = await loop.run_in_executor(None, conn.recv)
            if message == "stop":
                break
            conn.send({"cpu_s": time.process_time(), "packets_in": relay.packets_in,
                       "bytes_in": relay.bytes_in, "packets_out": relay.packets_out,
                       "messages_out": relay.messages_out,
                       "refused": relay.refused})
        await relay.close()
        await runner.cleanup()

    asyncio.run(main())


async def table(n, poses, codes, fps, seconds):
    import aiohttp
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from framework.inference.web.participant import Participant
    from framework.inference.web.provenance import public_hex

    names = [f"p{i}" for i in range(n)]
    keys = {name: Ed25519PrivateKey.generate() for name in names}
    roster = {name: public_hex(k) for name, k in keys.items()}
    parent, child = mp.Pipe()
    proc = mp.get_context("spawn").Process(target=relay_process, args=("bench", roster, child))
    proc.start()
    url = f"http://127.0.0.1:{parent.recv()}"
    people = [Participant(name, keys[name], "bench", roster) for name in names]
    async with aiohttp.ClientSession() as session:
        for p in people:
            await p.join(session, url)
        await asyncio.sleep(1.0)
        parent.send("stats")
        before = parent.recv()
        steps, start = int(fps * seconds), time.monotonic()
        for f in range(steps):
            for i, p in enumerate(people):
                k = (f + 7 * i) % len(codes)
                p.send(f, time.time() * 1e3, poses[k], codes[k])
            await asyncio.sleep(max(0.0, start + (f + 1) / fps - time.monotonic()))
        await asyncio.sleep(3.0)  # the last packets (a loaded machine delays them)
        parent.send("stats")
        after = parent.recv()
        received = [p.received() for p in people]
        refusals = sum(len(p.refusals) for p in people)
        late = sum(st.counts["late"] for p in people for st in p.streams.values())
        latency = np.concatenate([p.latency_ms for p in people])
        for p in people:
            await p.close()
    parent.send("stop")
    proc.join(30)
    cpu = after["cpu_s"] - before["cpu_s"]
    complete = all(set(r) == set(names) - {p.name} and min(r.values()) >= steps
                   for p, r in zip(people, received))
    return {"participants": n, "table_frames": steps,
            "relay_cpu_ms_per_frame": 1e3 * cpu / steps,
            "relay_cpu_ms_per_packet_in": 1e3 * cpu / max(1, after["packets_in"] - before["packets_in"]),
            "bytes_per_frame_per_participant": (after["bytes_in"] - before["bytes_in"]) / (n * steps),
            "packets_out": after["packets_out"] - before["packets_out"],
            "messages_out": after["messages_out"] - before["messages_out"],
            "sender_to_receiver_ms_p50": float(np.percentile(latency, 50)),
            "sender_to_receiver_ms_p95": float(np.percentile(latency, 95)),
            "relay_refused": after["refused"], "receiver_refusals": refusals,
            "everyone_received_everyone": complete,
            "fewest_received_of_one_sender": min(min(r.values(), default=0) for r in received),
            "late_dropped": late,
            "not_received": sum(steps - v for r in received for v in r.values()) - late}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--source", default=None)
    ap.add_argument("--participants", default="2,4,8")
    ap.add_argument("--frames", type=int, default=60, help="clip frames to take codes from")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--seconds", type=float, default=5.0)
    args = ap.parse_args()
    poses, codes = clip_codes(args.checkpoint, args.source, args.frames)
    rows = [asyncio.run(table(int(n), poses, codes, args.fps, args.seconds))
            for n in args.participants.split(",")]
    load = os.getloadavg()
    print(f"codes from {len(codes)} frames of {args.source or 'the synthetic clip'}, code size "
          f"{codes.shape[1]}; {args.fps:g} fps for {args.seconds:g} s; load {load[0]:.2f} "
          f"on {os.cpu_count()} CPUs")
    print("participants | relay CPU ms/frame | ms/packet | bytes/frame/participant | "
          "sender->receiver ms p50/p95 | all see all")
    for r in rows:
        print(f"{r['participants']:>12} | {r['relay_cpu_ms_per_frame']:>18.3f} | "
              f"{r['relay_cpu_ms_per_packet_in']:>9.3f} | "
              f"{r['bytes_per_frame_per_participant']:>23.1f} | "
              f"{r['sender_to_receiver_ms_p50']:>11.1f} / {r['sender_to_receiver_ms_p95']:<12.1f} | "
              f"{r['everyone_received_everyone']}")
    out = REPO / "bench" / "results" / "web_table.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "load": load, "cpus": os.cpu_count(),
                               "machine": platform.platform(), "source": args.source,
                               "code_frames": len(codes), "fps": args.fps,
                               "seconds": args.seconds}, indent=2) + "\n")


if __name__ == "__main__":
    main()
