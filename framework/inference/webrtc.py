"""The round table over WebRTC (``task=serve``): the page, signalling, peers and the live loop.

Two threads and the event loop:

- the *source* thread hands each frame over at its timestamp (a clip is paced at its fps and
  replayed; a camera as it delivers) into a one-frame mailbox;
- the *render* thread takes the newest frame and runs the real ``LiveStream`` on it
  (detect -> pose -> render; no face: the last code is held). A frame that arrives while another
  is being processed replaces the waiting one: late frames are dropped (counted), never queued;
- the asyncio loop (aiohttp, aiortc) publishes each result to every peer: the views as video
  (one tiled track, or one track per seat) and the per-stage ms on a data channel. A track
  takes the newest result whenever its encoder is ready, so a slow peer skips, never queues.

The door (``serve.*``): loopback by default, any other address only with the token printed in
the URL; at most ``max_peers`` peers; a peer not heard from for ``idle_timeout_s`` is closed;
a malformed request is answered 400 with one line. SIGINT/SIGTERM close every peer, stop both
threads and the loop's executor, and return.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from fractions import Fraction
from functools import cached_property
from pathlib import Path
from typing import Callable, Dict, Iterable, Iterator, List, Optional

import numpy as np
from aiohttp import web
from aiortc import (MediaStreamTrack, RTCConfiguration, RTCPeerConnection,
                    RTCSessionDescription)
from av import VideoFrame

from framework.core.errors import ConfigError, InputError
from framework.core.jsonread import parse_json
from framework.inference.access import is_loopback, token_ok
from framework.inference.door import OneLineRunner, one_line, one_line_errors, unusable_sdp
from framework.inference.live import STAGES, FrameOutcome, pad_even

#: RTP's video clock
VIDEO_CLOCK = 90_000
#: the frame-number marker: a white guard block, MARKER_BITS bits (MSB first), a black guard
MARKER_BITS = 12
MARKER_BLOCKS = MARKER_BITS + 2
#: the largest request body accepted (an SDP offer is a few kB)
MAX_BODY = 64 * 1024
PAGE = Path(__file__).with_name("table.html")


def marker_geometry(size: int) -> Dict[str, int]:
    """The marker of views ``size`` pixels high and (at least) wide: bits, block width, rows."""
    return {"bits": MARKER_BITS, "block": size // MARKER_BLOCKS, "rows": max(4, size // 16)}


def marker_for(size: int) -> Dict[str, int]:
    """``marker_geometry`` of ``size``-pixel views (padded to even sides), refused in one line
    where a block would be under 4 pixels wide (the page could not read it back)."""
    marker = marker_geometry(size + size % 2)
    if marker["block"] < 4:
        raise ConfigError(f"serve.marker needs stream.size >= {4 * MARKER_BLOCKS} "
                          f"(4 pixels per marker block), got {size}")
    return marker


def stamp(view: np.ndarray, seq: int, marker: Dict[str, int]) -> np.ndarray:
    """``view`` with ``seq % 2**bits`` burnt into its bottom rows as black/white blocks (the
    page reads it back from each decoded frame: glass-to-glass latency)."""
    bits = [1] + [(seq >> (MARKER_BITS - 1 - k)) & 1 for k in range(MARKER_BITS)] + [0]
    out = view.copy()
    block, rows = marker["block"], marker["rows"]
    for k, bit in enumerate(bits):
        out[-rows:, k * block:(k + 1) * block] = 255 * bit
    return out


# ------------------------------------------------------------------------ the live loop

@dataclass
class Arrival:
    frame: object
    at: float  # monotonic seconds
    epoch_ms: float  # the same moment on the wall clock (what the page compares with)


class Mailbox:
    """One slot, the newest wins: ``put`` returns the item it replaced (a dropped frame)."""

    def __init__(self):
        self._cond = threading.Condition()
        self._item: Optional[Arrival] = None
        self._closed = False

    def put(self, item: Arrival) -> Optional[Arrival]:
        with self._cond:
            replaced, self._item = self._item, item
            self._cond.notify()
            return replaced

    def take(self) -> Optional[Arrival]:
        """The newest item, waiting for one; None once closed and empty."""
        with self._cond:
            while self._item is None and not self._closed:
                self._cond.wait()
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


@dataclass
class Result:
    """One processed frame as it is published to the peers."""

    seq: int
    epoch_ms: float  # the source frame's timestamp, wall clock
    pts: int  # VIDEO_CLOCK ticks since the stream started
    views: List[np.ndarray]
    ms: Dict[str, float]
    status: str
    dropped: int  # frames dropped so far

    @cached_property
    def tiled(self) -> np.ndarray:
        return pad_even(np.concatenate(self.views, axis=1))

    def message(self) -> str:
        """The data channel's JSON for this frame."""
        return json.dumps({"seq": self.seq, "source_ms": self.epoch_ms, "status": self.status,
                           "dropped": self.dropped,
                           "ms": {k: round(self.ms[k], 2) for k in STAGES if k in self.ms}})


def paced(frames: Iterable, live_camera: bool, replay: bool, period: float,
          stop: threading.Event, t0: float) -> Iterator[Arrival]:
    """The source's frames as they are due: a clip at its timestamps from ``t0`` (monotonic)
    on, replayed (``replay``; the next pass ``period`` after the last frame), a camera as it
    delivers; until ``stop`` is set."""
    offset = 0.0
    while not stop.is_set():
        first = last = None
        for frame in frames:
            if live_camera:
                at = time.monotonic()
            else:
                first = frame.time_s if first is None else first
                at = t0 + offset + frame.time_s - first
                if stop.wait(max(0.0, at - time.monotonic())):
                    return
            last = frame.time_s
            if stop.is_set():
                return
            yield Arrival(frame, at, 1000.0 * (time.time() - (time.monotonic() - at)))
        if live_camera or not replay or first is None:
            return
        offset += last - first + period


class Pipeline:
    """``frames`` through ``runner`` (a ``LiveStream``) in real time, on the source and render
    threads; ``publish(result)`` is called from the render thread. Renders only while
    ``active`` is set (someone is watching). ``marker``: the geometry of the frame-number
    marker to burn into every view (None: none). ``tap(arrival)`` hears every frame the source
    delivers, watched or not (the host's code sender, serve.me: one reader of the camera)."""

    def __init__(self, runner, frames: Iterable, live_camera: bool, replay: bool, fps: float,
                 marker: Optional[Dict[str, int]] = None,
                 tap: Optional[Callable[[Arrival], None]] = None):
        self.runner, self.frames, self.live_camera = runner, frames, live_camera
        self.replay, self.period, self.marker, self.tap = replay, 1.0 / fps, marker, tap
        self.active = threading.Event()
        self.error: Optional[BaseException] = None
        self.dropped = 0
        self._mailbox, self._stop = Mailbox(), threading.Event()
        self._threads: List[threading.Thread] = []
        self._t0 = time.monotonic()

    def warm_up(self) -> None:
        """The first frame once, off the clock (start-up cost, not latency)."""
        self.runner.warm_up(next(iter(self.frames)))

    def start(self, publish: Callable[[Result], None],
              on_error: Callable[[BaseException], None]) -> None:
        self._t0 = time.monotonic()
        for name, target in (("source", self._read), ("render", lambda: self._render(publish))):
            thread = threading.Thread(target=self._guarded, args=(target, on_error),
                                      name=f"roundtable-{name}")
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        """Stop both threads and wait for them (a render in progress finishes first)."""
        self._stop.set()
        self._mailbox.close()
        for thread in self._threads:
            thread.join()
        self.runner.stats.frames.sort(key=lambda f: f.arrival_ms)

    def _guarded(self, target, on_error) -> None:
        try:
            target()
        except BaseException as err:  # reported by the task, not lost in a thread
            self.error = err
            on_error(err)
        finally:
            self._mailbox.close()

    def _read(self) -> None:
        for arrival in paced(self.frames, self.live_camera, self.replay, self.period,
                             self._stop, self._t0):
            if self.tap is not None:
                self.tap(arrival)
            if not self.active.is_set():
                continue
            replaced = self._mailbox.put(arrival)
            if replaced is not None:
                self.dropped += 1
                self.runner.stats.frames.append(FrameOutcome(
                    replaced.frame.index, 1000.0 * (replaced.at - self._t0), "dropped"))

    def _render(self, publish) -> None:
        seq = 0
        while True:
            item = self._mailbox.take()
            if item is None or self._stop.is_set():
                return
            result = self.runner.process(item.frame)
            ms = {**result.ms, "latency": 1000.0 * (time.monotonic() - item.at)}
            self.runner.stats.frames.append(FrameOutcome(
                item.frame.index, 1000.0 * (item.at - self._t0), result.status, ms))
            views = [pad_even(v) for v in result.views]
            if self.marker:
                views = [stamp(v, seq, self.marker) for v in views]
            publish(Result(seq, item.epoch_ms, round((item.at - self._t0) * VIDEO_CLOCK),
                           views, ms, result.status, self.dropped))
            seq += 1


# ------------------------------------------------------------------------ the door

@dataclass
class Peer:
    pc: object  # aiortc RTCPeerConnection
    heard: float  # monotonic: the last sign of life (offer, ping, connection state)
    channel: Optional[object] = None


@dataclass
class Table:
    """The aiohttp app around the published results: the page, ``/offer`` and the peers.

    ``tracks`` video tracks per peer (1 tiled, or one per seat); ``page`` is what the page is
    told (seat labels, sizes, marker geometry); ``on_peers(n)`` hears the peer count change.
    ``loopback``: the table is served on loopback, so its media stays there too: an offer's
    ICE candidates elsewhere are dropped (the server would send STUN checks to any address a
    client names) and no STUN server is asked (``media_on`` keeps the local gathering there).
    """

    tracks: int
    tiled: bool
    page: Dict[str, object]
    max_peers: int
    idle_timeout_s: float
    token: Optional[str] = None
    loopback: bool = False
    on_peers: Callable[[int], None] = lambda n: None
    #: more routes on the same app (the browser path's page, framework/inference/web/server.py)
    routes: Callable[[web.Application], None] = lambda app: None
    peers: List[Peer] = field(default_factory=list)
    served: int = 0
    latest: Optional[Result] = None

    def __post_init__(self):
        self._changed = asyncio.Event()

    # -- results
    def publish(self, result: Result) -> None:
        """(event loop) The newest result: wakes the tracks, sends the stats."""
        self.latest = result
        self._changed.set()
        self._changed = asyncio.Event()
        message = result.message()
        for peer in self.peers:
            if peer.channel is not None and peer.channel.readyState == "open":
                peer.channel.send(message)

    async def newer_than(self, seq: int) -> Result:
        while self.latest is None or self.latest.seq <= seq:
            await self._changed.wait()
        return self.latest

    # -- peers
    async def close(self, peer: Peer) -> None:
        if peer in self.peers:
            self.peers.remove(peer)
            self.on_peers(len(self.peers))
        await peer.pc.close()

    async def close_all(self) -> int:
        peers = list(self.peers)
        for peer in peers:
            await self.close(peer)
        return len(peers)

    async def close_idle(self) -> None:
        """Close peers not heard from for ``idle_timeout_s``, forever (cancelled at stop)."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(min(1.0, self.idle_timeout_s / 4))
            for peer in [p for p in self.peers
                         if loop.time() - p.heard > self.idle_timeout_s]:
                await self.close(peer)

    # -- HTTP
    def app(self):
        @web.middleware
        async def door(request, handler):
            if not token_ok(request.query.get("token"), self.token):
                return one_line(403, "this server needs the token printed at its start "
                                     "(?token=...)")
            return await handler(request)

        app = web.Application(middlewares=[one_line_errors, door], client_max_size=MAX_BODY)
        app.router.add_get("/", self._page)
        app.router.add_post("/offer", self._offer)
        self.routes(app)
        return app

    async def _page(self, request):
        config = json.dumps(self.page).replace("<", "\\u003c")  # inert inside <script>
        html = PAGE.read_text().replace("{{config}}", config)
        return web.Response(text=html, content_type="text/html")

    async def _offer(self, request):
        if len(self.peers) >= self.max_peers:
            return one_line(503, f"the table is full: {self.max_peers} peers at most "
                                 "(serve.max_peers)")
        try:  # the bytes, not request.json(): its charset (e.g. charset=foo) is the client's
            body = parse_json(await request.read(), "offer: the body", MAX_BODY)
        except InputError as err:
            return one_line(400, f"{err}; expected a JSON body {{\"type\": \"offer\", "
                                 f"\"sdp\": \"...\"}}")
        if not isinstance(body, dict) or body.get("type") != "offer" or \
                not isinstance(body.get("sdp"), str):
            return one_line(400, 'offer: expected a JSON body {"type": "offer", "sdp": "..."}')
        videos = sum(line.startswith("m=video") for line in body["sdp"].splitlines())
        if videos < self.tracks:
            return one_line(400, f"offer: {videos} video m-lines; this table sends "
                                 f"{self.tracks} video track(s) (offer one recvonly "
                                 "transceiver each)")
        loop = asyncio.get_running_loop()
        sdp = loopback_candidates(body["sdp"]) if self.loopback else body["sdp"]
        peer = Peer(RTCPeerConnection(RTCConfiguration(iceServers=[]) if self.loopback
                                      else None), loop.time())
        self.peers.append(peer)  # the seat is taken before the first await
        try:
            await peer.pc.setRemoteDescription(RTCSessionDescription(sdp, "offer"))
            for k in range(self.tracks):
                peer.pc.addTrack(ViewTrack(self, None if self.tiled else k))
            await peer.pc.setLocalDescription(await peer.pc.createAnswer())
        except Exception as err:  # aiortc's SDP parser fails in many ways; none may crash us
            await self.close(peer)
            return unusable_sdp("offer", err)
        self._watch(peer)
        self.served += 1
        self.on_peers(len(self.peers))
        answer = peer.pc.localDescription
        return web.json_response({"type": answer.type, "sdp": answer.sdp})

    def _watch(self, peer: Peer) -> None:
        loop = asyncio.get_running_loop()

        @peer.pc.on("datachannel")
        def _channel(channel):
            peer.channel = channel
            peer.heard = loop.time()

            @channel.on("message")
            def _message(_):
                peer.heard = loop.time()

        @peer.pc.on("connectionstatechange")
        async def _state():
            peer.heard = loop.time()
            if peer.pc.connectionState in ("failed", "closed"):
                await self.close(peer)


class ViewTrack(MediaStreamTrack):
    """One video track of a peer: the newest result's tiled image, or one seat's view."""

    kind = "video"

    def __init__(self, table: Table, seat: Optional[int]):
        super().__init__()
        self.table, self.seat, self._seq = table, seat, -1

    async def recv(self):
        result = await self.table.newer_than(self._seq)
        self._seq = result.seq
        image = result.tiled if self.seat is None else result.views[self.seat]
        frame = VideoFrame.from_ndarray(image, format="rgb24")
        frame.pts, frame.time_base = result.pts, Fraction(1, VIDEO_CLOCK)
        return frame


def loopback_candidates(sdp: str) -> str:
    """``sdp`` without its ICE candidates whose address is not loopback (``a=candidate:<f> <c>
    <transport> <priority> <address> ...``; mDNS names included)."""
    kept = [line for line in sdp.splitlines()
            if not line.startswith("a=candidate:") or
            (len(line.split()) > 4 and is_loopback(line.split()[4]))]
    return "\r\n".join(kept) + "\r\n"


# ------------------------------------------------------------------------ running it

@contextlib.contextmanager
def media_on(host: str):
    """Keep WebRTC media on loopback when the page is served on loopback: aioice would offer
    every interface's address as an ICE candidate; a local table needs none of them."""
    import aioice.ice

    if not is_loopback(host):
        yield
        return
    address = "::1" if host == "::1" else "127.0.0.1"
    original = aioice.ice.get_host_addresses
    aioice.ice.get_host_addresses = lambda use_ipv4, use_ipv6: [address]
    try:
        yield
    finally:
        aioice.ice.get_host_addresses = original


def table_for(door, opts, seats: int, marker: Optional[Dict[str, int]], token: Optional[str],
              routes: Callable[[web.Application], None]) -> Table:
    """The table ``serve.*`` (``door``) opens for the views ``stream.*`` (``opts``) renders of
    a ``seats``-seat table (``render.seats``): its tracks, the seat labels the page shows."""
    views = list(opts.views) or list(range(1, seats))
    labels = (["own"] if opts.own_view else []) + [str(s) for s in views]
    page = {"tracks": 1 if door.tiled else len(labels), "tiled": door.tiled,
            "seats": labels, "size": opts.size + opts.size % 2, "marker": marker}
    return Table(page["tracks"], door.tiled, page, door.max_peers, door.idle_timeout_s, token,
                 loopback=is_loopback(door.host), routes=routes)


async def serve(pipeline: Pipeline, table: Table, host: str, port: int,
                announce: Callable[[str], None]) -> int:
    """Serve until SIGINT/SIGTERM (or a pipeline error); returns the peers closed at the stop.
    Every peer is closed and both pipeline threads are joined before it returns."""
    loop = asyncio.get_running_loop()
    stopping = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stopping.set)
    table.on_peers = lambda n: pipeline.active.set() if n else pipeline.active.clear()
    runner = OneLineRunner(table.app(), handle_signals=False, access_log=None)
    await runner.setup()
    closed = 0
    try:
        site = web.TCPSite(runner, host, port)
        await site.start()
        bound = runner.addresses[0][1]
        query = f"?token={table.token}" if table.token else ""
        shown = socket.gethostname() if host in ("0.0.0.0", "::") else \
            f"[{host}]" if ":" in host else host  # an address others can open
        announce(f"http://{shown}:{bound}/{query}")
        pipeline.start(lambda result: loop.call_soon_threadsafe(table.publish, result),
                       lambda err: loop.call_soon_threadsafe(stopping.set))
        reaper = asyncio.create_task(table.close_idle())
        await stopping.wait()
        reaper.cancel()
        closed = await table.close_all()
    finally:
        pipeline.stop()
        await runner.cleanup()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    return closed
