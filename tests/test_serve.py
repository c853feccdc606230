"""task=serve: the live loop drops late frames, the door answers bad requests with one line,
limits peers and idle time, and the page works in a real browser until Ctrl-C stops it all."""

import asyncio
import json
import re
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

pytest.importorskip("aiortc", reason="task=serve needs the live extra: pip install '.[live]'")

from framework.core import registry  # noqa: E402
from framework.core.errors import ConfigError  # noqa: E402
from framework.inference.access import is_loopback, token_for, token_ok  # noqa: E402
from framework.inference.live import LiveFrame, LiveStats  # noqa: E402
from framework.inference.webrtc import (MARKER_BITS, Arrival, Mailbox, Pipeline,  # noqa: E402
                                        Table, marker_geometry, media_on, stamp)
from tests.browser import DECODED, ServeProcess, browser, page_until  # noqa: E402
from tests.conftest import compose  # noqa: E402
from tests.tiny_avatar import DATA  # noqa: E402
from tests.web_avatar import signed_table, web_baked  # noqa: E402,F401  (the session fixture)


# ------------------------------------------------------------------------- pure pieces

def test_who_may_connect():
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.3.2.1", "::1", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "192.168.1.5", "::", "example.org"))
    assert token_for("127.0.0.1") is None
    token = token_for("0.0.0.0")
    assert token and len(token) >= 20 and token != token_for("0.0.0.0")
    assert token_ok(None, None) and token_ok("anything", None)
    assert token_ok(token, token) and not token_ok(None, token) and not token_ok("x", token)


def test_marker_holds_the_frame_number_between_a_white_and_a_black_guard():
    marker = marker_geometry(96)
    view = np.full((96, 96, 3), 100, np.uint8)
    seq = 0b1010_0000_0011 + 4096  # the marker keeps seq mod 4096
    out = stamp(view, seq, marker)
    row = out[-marker["rows"] // 2, :, 0]
    blocks = [row[k * marker["block"] + marker["block"] // 2] for k in range(MARKER_BITS + 2)]
    assert blocks == [255] + [255 * int(b) for b in "101000000011"] + [0]
    assert np.array_equal(out[:-marker["rows"]], view[:-marker["rows"]])  # only the strip
    assert np.array_equal(view, np.full((96, 96, 3), 100, np.uint8))  # a copy


def test_mailbox_keeps_only_the_newest_frame():
    box = Mailbox()
    a, b = (Arrival(i, float(i), 0.0) for i in range(2))
    assert box.put(a) is None
    assert box.put(b) is a  # a was waiting: replaced, i.e. dropped
    assert box.take() is b
    box.put(a)
    box.close()
    assert box.take() is a and box.take() is None  # what waits is still taken, then none


class _SlowRunner:
    """A LiveStream stand-in whose processing takes longer than a frame lasts."""

    def __init__(self, seconds):
        self.seconds, self.stats, self.seen = seconds, LiveStats(), []

    def warm_up(self, frame):
        pass

    def process(self, frame):
        time.sleep(self.seconds)
        self.seen.append(frame.index)
        return LiveFrame("rendered", [np.zeros((4, 4, 3), np.uint8)], {"total": 1.0})


def test_late_frames_are_dropped_not_queued():
    from framework.data.video import Frame

    frames = [Frame(i, np.zeros((4, 4, 3), np.uint8), i / 1000.0) for i in range(50)]
    runner, published = _SlowRunner(0.05), []
    pipeline = Pipeline(runner, frames, live_camera=False, replay=False, fps=1000.0)
    pipeline.active.set()
    pipeline.start(published.append, lambda err: None)
    deadline = time.monotonic() + 60
    while runner.seen[-1:] != [49] and time.monotonic() < deadline:
        time.sleep(0.01)
    pipeline.stop()
    assert pipeline.error is None
    assert runner.seen[-1] == 49  # the newest frame is always processed
    assert runner.seen == sorted(set(runner.seen))  # in order, each once
    statuses = [f.status for f in runner.stats.frames]
    assert len(statuses) == 50 and statuses.count("dropped") == 50 - len(runner.seen) > 0
    assert [r.seq for r in published] == list(range(len(runner.seen)))
    assert [r.pts for r in published] == sorted(r.pts for r in published)
    assert published[-1].dropped == 50 - len(runner.seen)


# ------------------------------------------------------------------------- the door

def _table(**options):
    config = {"tracks": 1, "tiled": True, "page": {"tracks": 1, "tiled": True, "seats": ["2"],
                                                    "size": 16, "marker": None},
              "max_peers": 2, "idle_timeout_s": 30.0}
    return Table(**{**config, **options})


def _with_client(table, check):
    """Run ``check(client)`` against ``table``'s app on a loopback port."""
    from aiohttp.test_utils import TestClient, TestServer

    async def main():
        with media_on("127.0.0.1"):
            async with TestClient(TestServer(table.app(), host="127.0.0.1")) as client:
                await check(client)
                await table.close_all()

    asyncio.run(main())


async def _offer(videos=1):
    """A real offer from an aiortc peer: ``videos`` recvonly video transceivers + a channel."""
    from aiortc import RTCPeerConnection

    pc = RTCPeerConnection()
    for _ in range(videos):
        pc.addTransceiver("video", direction="recvonly")
    pc.createDataChannel("stats")
    await pc.setLocalDescription(await pc.createOffer())
    return pc, {"type": "offer", "sdp": pc.localDescription.sdp}


def test_bad_requests_get_one_line_and_the_server_carries_on():
    async def check(client):
        async def answer(response, status, text):
            body = await response.text()
            assert response.status == status, body
            assert body.count("\n") == 1 and body.startswith("roundtable: error: ")
            assert text in body

        await answer(await client.post("/offer", data=b"\xff not json"), 400, "expected a JSON")
        await answer(await client.post("/offer", json=["offer"]), 400, "expected a JSON")
        await answer(await client.post("/offer", json={"type": "answer", "sdp": "v=0"}), 400,
                     "expected a JSON")
        await answer(await client.post("/offer", json={"type": "offer", "sdp": "v=0\r\n"}),
                     400, "0 video m-lines")
        garbage = "v=0\r\nm=video 9 UDP/TLS/RTP/SAVPF 96\r\na=rtpmap:x\r\nc=IN\r\n"
        await answer(await client.post("/offer", json={"type": "offer", "sdp": garbage}), 400,
                     "the SDP cannot be used")
        pc, offer = await _offer(videos=1)
        cut = offer["sdp"][: len(offer["sdp"]) // 2]  # a real offer, truncated
        await answer(await client.post("/offer", json={"type": "offer", "sdp": cut}), 400,
                     "the SDP cannot be used")
        await pc.close()
        await answer(await client.post("/offer", data=b"x" * 100_000), 413, "too large")
        await answer(await client.get("/offer"), 405, "not allowed")
        await answer(await client.get("/nothing"), 404, "not found")
        assert not table.peers  # nothing half-made is kept
        page = await client.get("/")
        assert page.status == 200 and '"seats": ["2"]' in await page.text()

    table = _table()
    _with_client(table, check)


def test_off_loopback_every_request_needs_the_token():
    async def check(client):
        for path in ("/", "/?token=wrong"):
            response = await client.get(path)
            assert response.status == 403 and "token" in await response.text()
        assert (await client.post("/offer?token=wrong", json={})).status == 403
        assert (await client.get("/?token=s3cret")).status == 200

    _with_client(_table(token="s3cret"), check)


def test_peer_limit_and_idle_time_out():
    table = _table(max_peers=2, idle_timeout_s=0.5)
    counts = []
    table.on_peers = counts.append

    async def check(client):
        clients = []
        for _ in range(2):
            pc, offer = await _offer()
            clients.append(pc)
            response = await client.post("/offer", json=offer)
            assert response.status == 200
            assert (await response.json())["type"] == "answer"
        pc, offer = await _offer()
        clients.append(pc)
        full = await client.post("/offer", json=offer)
        assert full.status == 503 and "serve.max_peers" in await full.text()
        reaper = asyncio.create_task(table.close_idle())
        deadline = time.monotonic() + 30
        while table.peers and time.monotonic() < deadline:  # nobody pings: both go idle
            await asyncio.sleep(0.05)
        reaper.cancel()
        assert not table.peers
        assert (await client.post("/offer", json=offer)).status == 200  # a seat is free again
        for pc in clients:
            await pc.close()

    _with_client(table, check)
    assert table.served == 3 and counts[:2] == [1, 2] and 0 in counts


def test_serve_config_errors_are_one_line(tiny_avatar, tmp_path):
    def run(overrides):
        cfg = compose(DATA + ["task=serve"] + overrides)
        return registry.build("task", cfg.task, where="task").run(cfg, tmp_path)

    with pytest.raises(ConfigError, match="needs avatar"):
        run([])
    with pytest.raises(ConfigError, match="serve.marker needs stream.size >= 56"):
        run([f"avatar={tiny_avatar}", "serve.marker=true", "stream.size=32"])
    with pytest.raises(ConfigError, match="serve.max_peers"):
        run([f"avatar={tiny_avatar}", "serve.max_peers=0"])
    with pytest.raises(ConfigError, match="serve.relay=True: must be false without "
                                          "serve.web_package"):
        run([f"avatar={tiny_avatar}", "serve.relay=true"])


# ------------------------------------------------------------------------- a real browser

def test_serve_in_a_real_browser_then_ctrl_c(tiny_avatar, tmp_path, artefacts):
    served = ServeProcess(DATA + [f"avatar={tiny_avatar}", "stream.size=56",
                                  "stream.views=[2,3]", "serve.marker=true"], tmp_path / "run")
    try:
        url = served.url()
        with browser() as context:
            page = context.new_page()
            page.goto(url)
            page_until(page, "() => window.roundtable.state === 'connected'", "the connection")
            # at least 30 video frames decoded, over the two seats' tracks
            page_until(page, f"async () => (await ({DECODED})()) >= 30", "30 decoded frames")
            assert page.evaluate(DECODED) >= 30
            # the page shows the latencies the data channel carries
            page_until(page, "() => document.querySelector('#stage-glass')", "glass-to-glass")
            for stage in ("pose", "render", "total", "latency", "glass"):
                cells = page.locator(f"#stage-{stage} td").all_inner_texts()
                assert len(cells) == 4 and all(re.fullmatch(r"\d+\.\d", c) for c in cells[1:])
            glass = page.evaluate("() => window.roundtable.glass")
            for track in (0, 1):  # one track per seat, each mapped to its video
                seqs = [g["seq"] for g in glass if g["track"] == track]
                assert len(seqs) >= 5 and seqs == sorted(set(seqs))  # only ever newer frames
            assert all(g["ms"] > 0 for g in glass)  # decoded after the source frame arrived
            page.screenshot(path=str(artefacts / "serve.png"))
            assert served.interrupt() == 0
            # the server closed the peer: the page's data channel went down with it
            page_until(page, "() => window.roundtable.channel.readyState === 'closed'",
                       "the server to close the peer", timeout=30)
    finally:
        served.close()
    assert any(re.search(r"closed 1 peer\(s\), 0 thread\(s\) left", line)
               for line in served.lines), "\n".join(served.lines[-20:])
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["peers_served"] == 1 and metrics["peers_closed_at_stop"] == 1
    assert metrics["threads_left"] == 0
    assert metrics["rendered_frames"] >= 15 and metrics["no_face_frames"] == 0  # 30 / 2 seats
    log = json.loads((tmp_path / "run" / "stream_frames.json").read_text())
    assert {f["status"] for f in log} <= {"rendered", "dropped"}


def test_serve_hosts_the_relay_two_python_participants_call_through_it(  # noqa: F811
        tiny_avatar, web_baked, tmp_path):
    """task=serve with serve.relay=true is a whole call: the page, the table's packages and
    the relay on the video path's app; two participants (the packages' owners) join it,
    receive every packet of the other, the relay refuses a forgery, and Ctrl-C stops it all."""
    import aiohttp

    from framework.inference.web.packets import CodePacket, encode
    from framework.inference.web.participant import Participant
    from framework.inference.web.provenance import public_hex
    from framework.rendering.avatar import load_avatar

    # five at the table (issue 32: 5-8 crashed at the default render.seats=6); two call
    baked = load_avatar(web_baked)
    table = signed_table(baked, tmp_path / "table", ["alice", "bob", "carol", "dave", "erin"])
    roster = {n: public_hex(k) for n, k in table.items()}
    keys = {n: table[n] for n in ("alice", "bob")}
    served = ServeProcess(DATA + [f"avatar={tiny_avatar}", "stream.size=32",
                                  f"serve.web_package={tmp_path / 'table'}", "serve.relay=true"],
                          tmp_path / "run")

    async def call(url, call_id):
        people = [Participant(n, keys[n], call_id, roster) for n in keys]
        async with aiohttp.ClientSession() as session:
            async with session.get(f"{url}/avatar?me=bob") as r:
                page = await r.text()
            for p in people:
                await p.join(session, url)
            for _ in range(100):  # each other's hellos
                if all(p.streams for p in people):
                    break
                await asyncio.sleep(0.1)
            for frame in range(5):
                for p in people:
                    p.send(frame, frame * 33.3, np.zeros(6), np.full(baked.graph.code_dim,
                                                                     0.1 * frame))
                await asyncio.sleep(0.03)
            alice = people[0]
            forged = bytearray(encode(CodePacket(alice.slot, 5, 0.0, (0,) * 6,
                                                 np.zeros(baked.graph.code_dim)), alice.key,
                                      call_id))
            forged[-1] ^= 1
            alice.channel.send(bytes(forged))
            await asyncio.sleep(1.0)
            received = {p.name: p.received() for p in people}
            refusals = [r for p in people for r in p.refusals]
            for p in people:
                await p.close()
        return page, received, refusals

    try:
        url = served.url().rstrip("/")
        announced = [re.search(r"relay: call (\S+), roster (.*) \(POST /join\)", line)
                     for line in served.lines]
        found = [m for m in announced if m]
        assert found and found[0].group(2) == "alice, bob, carol, dave, erin", \
            "\n".join(served.lines[-20:])
        call_id = found[0].group(1)
        page, received, refusals = asyncio.run(call(url, call_id))
        assert served.interrupt() == 0
    finally:
        served.close()
    assert json.dumps(call_id) in page and '"me": "bob"' in page  # the page is in the call
    assert '"package": "package/alice/"' in page and '"package": "package/bob/"' in page
    assert received == {"alice": {"bob": 5}, "bob": {"alice": 5}} and refusals == []
    assert any("relay: alice: code packet refused: forged" in line for line in served.lines)
    assert any(re.search(r"closed 0 peer\(s\), 0 thread\(s\) left", line)
               for line in served.lines), "\n".join(served.lines[-20:])


def test_hostile_offer_bodies_are_client_errors():
    """Issue 21.10: a 60 kB ``[[[[...`` body (a RecursionError) and ``charset=foo`` (a
    LookupError) were HTTP 500s; both are one-line 400s, and the server carries on."""
    async def check(client):
        for response in (await client.post("/offer", data=b"[" * 60_000),
                         await client.post("/offer", data=json.dumps({"type": "offer"}),
                                           headers={"Content-Type":
                                                    "application/json; charset=foo"})):
            body = await response.text()
            assert response.status == 400, body
            assert body.count("\n") == 1 and body.startswith("roundtable: error: offer")
        assert (await client.get("/")).status == 200

    _with_client(_table(), check)


RAW = {  # what aiohttp refuses before any handler runs
    "a request line over 8190 bytes": b"GET /" + b"a" * 9000 + b" HTTP/1.1\r\nHost: x\r\n\r\n",
    "a header over 8190 bytes": b"GET / HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 9000 +
    b"\r\n\r\n",
    "a bad chunk size": b"POST /offer HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
    b"zz\r\nabc\r\n0\r\n\r\n",
    "TLS on the HTTP port": b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(64),
}


@pytest.mark.parametrize("case", list(RAW))
def test_what_aiohttp_refuses_itself_is_one_line_too(case, caplog):
    """Issue 32: these got aiohttp's own plain-text pages (and a traceback in the log); the
    door's runner (webrtc.serve's) answers them in the server's one line, logged in one."""
    from aiohttp import web

    from framework.inference.door import OneLineRunner

    async def main():
        runner = OneLineRunner(_table().app(), access_log=None)
        await runner.setup()
        await web.TCPSite(runner, "127.0.0.1", 0).start()
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", runner.addresses[0][1])
            writer.write(RAW[case])
            await writer.drain()
            answer = await asyncio.wait_for(reader.read(), 30)
            writer.close()
            page = await _get(runner.addresses[0][1])  # and the server carries on
        finally:
            await runner.cleanup()
        return answer, page

    with caplog.at_level("DEBUG"):
        answer, page = asyncio.run(main())
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.split(b"\r\n")[0].endswith(b"400 Bad Request"), answer[:200]
    text = body.decode()
    assert text.count("\n") == 1 and text.startswith("roundtable: error: the request cannot be "
                                                      "read: "), text
    expected = {"TLS on the HTTP port": "this port speaks HTTP, not TLS",
                "a bad chunk size": "chunk size"}.get(case, "line over 8190 bytes")
    assert expected in text
    assert not any(r.exc_info for r in caplog.records), [r.getMessage() for r in caplog.records]
    assert page == 200


async def _get(port):
    import aiohttp

    async with aiohttp.ClientSession() as session:
        async with session.get(f"http://127.0.0.1:{port}/") as r:
            return r.status


def test_a_table_on_loopback_drops_an_offers_other_candidates():
    """Issue 21.5: bound to 127.0.0.1, a client's offer naming another address of the host made
    the server send STUN checks there; only loopback candidates are kept."""
    from framework.inference.webrtc import loopback_candidates

    foreign = ["a=candidate:9 1 udp 2130706431 192.0.2.7 40000 typ host",
               "a=candidate:8 1 udp 2130706431 2001:db8::7 40001 typ host",
               "a=candidate:7 1 udp 2130706431 6c3e4a10-aa.local 40002 typ host"]
    mine = "a=candidate:1 1 udp 2130706431 127.0.0.1 40003 typ host"
    sdp = "\r\n".join(["v=0", "m=video 9 UDP/TLS/RTP/SAVPF 96", mine, *foreign, "a=end"])
    assert loopback_candidates(sdp) == "\r\n".join(["v=0", "m=video 9 UDP/TLS/RTP/SAVPF 96",
                                                    mine, "a=end"]) + "\r\n"

    async def check(client):
        pc, offer = await _offer()
        lines = offer["sdp"].split("\r\n")
        at = next(i for i, line in enumerate(lines) if line.startswith("a=candidate:"))
        offer["sdp"] = "\r\n".join(lines[:at + 1] + foreign + lines[at + 1:])
        response = await client.post("/offer", json=offer)
        assert response.status == 200, await response.text()
        remote = table.peers[0].pc.remoteDescription.sdp
        assert "127.0.0.1" in remote and not any(c.split()[4] in remote for c in foreign)
        await pc.close()

    table = _table(loopback=True)
    _with_client(table, check)


JSON = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
                    lambda inner: st.lists(inner, max_size=4) |
                    st.dictionaries(st.sampled_from(["type", "sdp", "x"]) | st.text(), inner,
                                    max_size=4), max_leaves=12)


@settings(max_examples=12, derandomize=True, deadline=None, database=None)
@given(body=st.one_of(JSON.map(lambda v: json.dumps(v).encode()), st.binary(max_size=200),
                      st.fixed_dictionaries({"type": st.just("offer"), "sdp": st.text()})
                      .map(lambda v: json.dumps(v).encode())))
def test_any_offer_body_gets_one_line_never_a_server_error(body):
    """The property of tests/test_faults.py for the server's JSON: whatever the body, a
    one-line client error (or an answer), never a 500."""
    async def check(client):
        response = await client.post("/offer", data=body)
        text = await response.text()
        assert response.status in (200, 400), (response.status, text)
        if response.status == 400:
            assert text.count("\n") == 1 and text.startswith("roundtable: error: offer")

    _with_client(_table(), check)
