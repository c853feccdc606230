"""A table of three on the code path: one page (headless Chromium) joined to the relay renders
every remote participant from their own signed package and their own code stream, each at its
seat, as the framework renders that participant's code (two baked avatars through the fused
marcher, a Gaussian head through the rasteriser); a forged packet for
one participant (through the relay, or handed to the page by a relay that does not check)
changes neither that participant's seat nor anyone else's."""

from __future__ import annotations

import asyncio
import base64
import json

import numpy as np
import pytest
import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from tests.browser import browser, page_until
from tests.web_avatar import avatar_variants, signed_table, web_baked  # noqa: F401
from tests.web_splats import splat_checkpoint, splat_variants  # noqa: F401

SIZE = 32
WARP_RES = 8
MIN_PSNR = 40.0  # tests/test_web_page.py's tolerance
CALL = "call-3"
#: who sits at the table with which avatar (three different packages, three signatures)
SEATED = {"alice": "rigid", "bob": "deformed", "carol": "splats"}


@pytest.fixture(scope="module")
def table(web_baked, splat_checkpoint, tmp_path_factory):  # noqa: F811
    from framework.inference.web.package import export_web
    from framework.inference.web.provenance import consent_record

    avatars = {**avatar_variants(web_baked), "splats": splat_variants(splat_checkpoint)["deformed"]}
    root = tmp_path_factory.mktemp("table")
    keys = {name: Ed25519PrivateKey.generate() for name in SEATED}
    for name, variant in SEATED.items():
        export_web(avatars[variant], root / name, consent_record(keys[name], name, __file__),
                   keys[name].sign, warp_grid_res=WARP_RES)
    return root, keys, {name: avatars[variant] for name, variant in SEATED.items()}


def _run(loop, coro):
    return asyncio.run_coroutine_threadsafe(coro, loop).result(60)


def _image(data):
    return np.frombuffer(base64.b64decode(data), np.uint8).reshape(SIZE, SIZE, 4)[..., :3] / 255.0


def _psnr(a, b):
    return float(-10 * np.log10(np.mean((a - b) ** 2)))


def _truth(avatar, camera, code):
    from framework.core.config import InferenceConfig

    renderer = avatar.renderer(InferenceConfig(kernels="warp", warp_grid_res=WARP_RES))
    assert renderer.path_report() == "render path rasterise" if avatar.graph.splatted else \
        renderer.active["fused_march"]
    K, c2h = (torch.as_tensor(camera[k], dtype=torch.float32) for k in ("K", "camToHead"))
    rgb = renderer.render_view(K, c2h, SIZE, SIZE, renderer.prepare(code))["rgb"]
    return rgb.clamp(0, 1).numpy()


def test_the_page_renders_every_participant_and_a_forgery_changes_no_seat(table):
    import aiohttp

    from framework.inference.web.packets import CodePacket, encode
    from framework.inference.web.participant import Participant
    from framework.inference.web.provenance import public_hex
    from framework.inference.web.relay import Relay, hello_message
    from framework.core.config import RenderConfig
    from framework.inference.web.server import page_cameras, serving

    root, keys, avatars = table
    viewer = Ed25519PrivateKey.generate()
    roster = {**{n: public_hex(k) for n, k in keys.items()}, "dave": public_hex(viewer)}
    cameras = page_cameras(list(SEATED), RenderConfig(), SIZE)
    log = []
    relay = Relay(CALL, roster, log=log.append)
    config = {"call": CALL, "me": "dave", "headMotion": False, "cameras": cameras,
              "roster": roster}  # the whole call's: a sender's slot is its place in it
    gen = torch.Generator().manual_seed(5)
    codes = {n: torch.randn(3, avatars[n].graph.code_dim, generator=gen) for n in SEATED}

    async def join(url):
        people = {n: Participant(n, keys[n], CALL, roster) for n in SEATED}
        async with aiohttp.ClientSession() as session:
            for p in people.values():
                await p.join(session, url)
        return people

    async def send(people, frame):
        for name, p in people.items():
            p.send(frame, frame * 33.3, np.zeros(6), codes[name][frame].numpy())

    async def leak(data):  # a relay that forwards what it did not check, to the page
        listener = next(m for m in relay.members if m.name is None)
        relay._outbox.setdefault(listener, []).append(data)

    seats_state = "() => window.roundtable.seats.map(s => [s.name, s.renderedFrame, s.stream " \
                  "&& s.stream.counts])"
    loop = asyncio.new_event_loop()
    with serving(root, page_config=config, app=relay.app(), loop=loop) as url, \
            browser() as context:
        page = context.new_page()
        page.goto(url)
        page_until(page, "() => window.roundtable.relay || window.roundtable.error", "joining")
        assert page.evaluate("() => window.roundtable.error") is None
        people = _run(loop, join(url.rsplit("/", 1)[0]))
        try:
            page_until(page, "() => window.roundtable.seats.every(s => s.stream)", "3 grants")
            for frame in range(3):
                _run(loop, send(people, frame))
            page_until(page, "() => window.roundtable.seats.every(s => s.renderedFrame === 2)",
                       "every seat's frame 2")
            shown = page.evaluate("() => window.roundtable.seats.map(s => [s.name, s.shown()])")
            before = page.evaluate(seats_state)
            alice, bob = people["alice"], people["bob"]
            forged = bytearray(encode(CodePacket(alice.slot, 3, 0.0, (0,) * 6,
                                                 -codes["alice"][2].numpy()), alice.key, CALL))
            forged[-1] ^= 1
            as_bob = encode(CodePacket(bob.slot, 3, 0.0, (0,) * 6, -codes["bob"][2].numpy()),
                            alice.key, CALL)  # alice's key, bob's slot: forged for bob
            _run(loop, _raw(alice, bytes(forged)))  # the relay refuses it
            for data in (bytes(forged), as_bob):
                _run(loop, leak(data))  # the page must refuse these itself
            page_until(page, "() => window.roundtable.seats.filter(s => s.stream.counts.forged)"
                             ".length === 2", "the page's refusals")
            _run(loop, asyncio.sleep(0.5))
            after = page.evaluate("() => window.roundtable.seats.map(s => [s.name, s.shown()])")
            state = page.evaluate(seats_state)
            glass = page.evaluate("() => window.roundtable.glass.map(g => [g.participant, "
                                  "g.frame])")
            # issue 32: bob's own valid hello claiming alice's slot, handed to the page by a
            # relay that forwards it: the page keys streams by name, so alice's next frame
            # still reaches alice's seat
            listener = next(m for m in relay.members if m.name is None)
            _run(loop, _raw(listener, hello_message("bob", bob.key, bob.grant, alice.slot)))
            _run(loop, _raw(alice, encode(CodePacket(alice.slot, 3, 0.0, (0,) * 6,
                                                     codes["alice"][1].numpy()), alice.key, CALL)))
            page_until(page, "() => window.roundtable.seats.find(s => s.name === 'alice')"
                             ".renderedFrame === 3", "alice's frame 3 at alice's seat")
            claimed = page.evaluate(seats_state)
        finally:
            for p in people.values():
                _run(loop, p.close())
            _run(loop, relay.close())
    assert [name for name, _ in shown] == list(SEATED)  # one seat per remote participant
    truths = {n: _truth(avatars[n], cameras[n], _sent(codes[n][2])) for n in SEATED}
    for name, data in shown:
        image = _image(data)
        scores = {other: _psnr(image, truth) for other, truth in truths.items()}
        print(f"{name}: page vs the framework {scores[name]:.1f} dB; vs the others' "
              + ", ".join(f"{o} {s:.1f}" for o, s in scores.items() if o != name))
        assert scores[name] >= MIN_PSNR  # this participant's code at this participant's seat
        assert all(s < scores[name] - 10 for o, s in scores.items() if o != name)
    assert any("alice: code packet refused: forged" in line for line in log)
    assert after == shown  # no seat's pixels moved
    clean = {"accepted": 3, "late": 0, "replayed": 0, "forged": 0}
    assert [c for _, _, c in before] == [clean] * 3
    counts = {name: c for name, _, c in state}  # one refusal each, at its own seat
    assert counts == {"alice": {**clean, "forged": 1}, "bob": {**clean, "forged": 1},
                      "carol": clean}
    assert [(n, f) for n, f, _ in state] == [(n, 2) for n in SEATED]  # frame 2 still shown
    assert [(n, f) for n, f, _ in claimed] == [("alice", 3), ("bob", 2), ("carol", 2)]
    assert {n: c for n, _, c in claimed} == {**counts, "alice": {**counts["alice"],
                                                                 "accepted": 4}}
    for name in SEATED:  # each draw is logged for glass to glass: newer frames only, 2 last
        drawn = [f for n, f in glass if n == name]
        assert drawn == sorted(set(drawn)) and drawn[-1] == 2


def _sent(code):
    """The code as the packet carries it (float16)."""
    return torch.from_numpy(code.numpy().astype(np.float16).astype(np.float32))


async def _raw(sender, data):
    sender.channel.send(data)


@pytest.mark.parametrize("people", [2, 5, 8])
def test_a_table_of_2_5_or_8_serves_at_the_default_settings(people, web_baked, tmp_path):  # noqa: F811
    """Issue 32: at the default render.seats=6 a table of 5 to 8 died in seat_cameras; every
    participant now gets a seat of its own (the table grows to people + 1 seats), all of them
    join the relay of task=serve's routes and each receives every other's packets."""
    import re

    import aiohttp
    from aiohttp import web

    from framework.geometry.cameras import round_table_seats
    from framework.inference.web.participant import Participant
    from framework.inference.web.provenance import public_hex
    from framework.inference.web.server import call_routes, read_table
    from framework.rendering.avatar import load_avatar
    from tests.conftest import compose

    names = ["alice", "bob", "carol", "dave", "erin", "frank", "grace", "heidi"][:people]
    keys = signed_table(load_avatar(web_baked), tmp_path, names)
    roster = {n: public_hex(k) for n, k in keys.items()}
    render = compose().render
    assert render.seats == 6  # the defaults
    log = []

    async def call():
        app = web.Application()
        call_routes(read_table(tmp_path), True, SIZE, render, log.append)(app)
        runner = web.AppRunner(app, access_log=None)
        await runner.setup()
        await web.TCPSite(runner, "127.0.0.1", 0).start()
        url = f"http://127.0.0.1:{runner.addresses[0][1]}"
        async with aiohttp.ClientSession() as session:
            async with session.get(f"{url}/avatar?me=alice") as r:
                page = await r.text()
            call_id = re.search(r'"call": "(call-[0-9a-f]+)"', page).group(1)
            seated = [Participant(n, keys[n], call_id, roster) for n in names]
            for p in seated:
                await p.join(session, url)
            for _ in range(600):  # every hello (30 s at most)
                if all(len(p.streams) == people - 1 for p in seated):
                    break
                await asyncio.sleep(0.05)
            for frame in range(2):
                for p in seated:
                    p.send(frame, 0.0, np.zeros(6), np.zeros(4))
                await asyncio.sleep(0.05)
            for _ in range(600):
                if all(sum(p.received().values()) == 2 * (people - 1) for p in seated):
                    break
                await asyncio.sleep(0.05)
            received = {p.name: p.received() for p in seated}
            for p in seated:
                await p.close()
        await runner.cleanup()
        return page, received

    page, received = asyncio.run(call())
    cameras = json.loads(re.search(r"const config = (\{.*\});", page).group(1))["cameras"]
    table = round_table_seats(max(6, people + 1), 0.6, 0.0, 30.0, (SIZE, SIZE))
    assert list(cameras) == names
    for k, name in enumerate(names):  # the k-th participant at seat k + 1, each its own
        assert np.allclose(cameras[name]["camToHead"], table[k][1])
    assert len({json.dumps(c["camToHead"]) for c in cameras.values()}) == people
    assert received == {n: {o: 2 for o in names if o != n} for n in names}
