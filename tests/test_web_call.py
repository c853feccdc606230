"""The code path end to end: a sender's code packets through the relay (aiortc) to the
receiver's page (headless Chromium, WebRTC data channel), checked there and rendered: the
page's view of the last code and pose matches the framework's (the live path's head motion),
a forgery is refused in the relay's log,
and a stream whose key grant is not signed by the package's owner is refused on the page."""

from __future__ import annotations

import asyncio
import base64
import contextlib

import numpy as np
import pytest
import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from tests.browser import browser, page_until
from tests.web_avatar import web_baked  # noqa: F401  (the session fixture)

SIZE = 32


@pytest.fixture(scope="module")
def call(web_baked, tmp_path_factory):  # noqa: F811
    from framework.rendering.avatar import load_avatar
    from framework.inference.web.package import export_web
    from framework.inference.web.provenance import consent_record

    avatar = load_avatar(web_baked)
    with torch.no_grad():
        avatar.graph.field.density_table[1:] += 4.0
    alice = Ed25519PrivateKey.generate()
    folder = tmp_path_factory.mktemp("call") / "alice"
    export_web(avatar, folder, consent_record(alice, "alice", __file__), alice.sign)
    return avatar, alice, folder


def _camera():
    from framework.geometry.cameras import round_table_seats

    K, c2h = round_table_seats(6, 0.6, 0.0, 30.0, (SIZE, SIZE))[1]
    return torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(c2h, dtype=torch.float32)


def _run(loop, coro):
    return asyncio.run_coroutine_threadsafe(coro, loop).result(60)


@contextlib.contextmanager
def _call(call, roster_key, sender_key):
    """A relay whose roster names ``roster_key`` for alice, the page joined as bob (showing
    alice's package), and alice's Python sender joined with ``sender_key``: yields
    ``(page, loop, sender, log)``."""
    import aiohttp

    from framework.inference.web.participant import Participant
    from framework.inference.web.provenance import public_hex
    from framework.inference.web.relay import Relay
    from framework.inference.web.server import serving

    _, alice, folder = call
    log = []  # the relay's
    roster = {"alice": public_hex(roster_key), "bob": public_hex(Ed25519PrivateKey.generate())}
    relay = Relay("call-1", roster, log=log.append)
    K, c2h = _camera()
    config = {"call": "call-1", "me": "bob", "roster": {"alice": public_hex(alice)},
              "cameras": {"alice": {"K": K.tolist(), "camToHead": c2h.tolist(), "size": SIZE}}}

    async def join(url):
        sender = Participant("alice", sender_key, "call-1", roster)
        async with aiohttp.ClientSession() as session:
            await sender.join(session, url)
        return sender

    loop = asyncio.new_event_loop()
    with serving(folder, page_config=config, app=relay.app(), loop=loop) as url, \
            browser() as context:
        page = context.new_page()
        page.goto(url)
        page_until(page, "() => window.roundtable.relay || window.roundtable.error", "joining")
        sender = _run(loop, join(url.rsplit("/", 1)[0]))
        try:
            yield page, loop, sender, log
        finally:
            _run(loop, sender.close())
            _run(loop, relay.close())


def test_codes_reach_the_page_and_render_as_the_framework_does(call):
    from framework.core.config import InferenceConfig
    from framework.inference.web.packets import CodePacket, encode

    avatar, alice, _ = call
    codes = torch.randn(5, avatar.graph.code_dim, generator=torch.Generator().manual_seed(3))
    with _call(call, alice, alice) as (page, loop, sender, log):
        sizes = [_run(loop, _send(sender, f, codes[f])) for f in range(5)]
        page_until(page, "() => window.roundtable.seats[0].renderedFrame === 4", "frame 4 rendered")
        forged = bytearray(encode(CodePacket(sender.slot, 5, 0.0, (0,) * 6, codes[0].numpy()),
                                  sender.key, "call-1"))
        forged[50] ^= 1
        _run(loop, _raw(sender, bytes(forged)))
        _run(loop, _raw(sender, encode(CodePacket(sender.slot, 2, 0.0, (0,) * 6,
                                                  codes[2].numpy()), sender.key, "call-1")))
        _run(loop, asyncio.sleep(1.0))
        counts = page.evaluate("() => window.roundtable.seats[0].stream.counts")
        data = page.evaluate("() => window.roundtable.seats[0].shown()")
        bytes_seen = page.evaluate("() => window.roundtable.seats[0].stream.bytes")
    assert sizes == [56 + 2 * avatar.graph.code_dim] * 5 and bytes_seen == sum(sizes)
    assert counts == {"accepted": 5, "late": 0, "replayed": 0, "forged": 0}  # relay dropped them
    assert any("alice: code packet refused: forged" in line for line in log)
    assert any("alice: code packet refused: replayed (frame 2" in line for line in log)
    code = torch.from_numpy(codes[4].numpy().astype(np.float16).astype(np.float32))  # as sent
    import cv2

    from framework.geometry.rigid import invert_rigid
    from framework.inference.live import head_motion

    head = np.eye(4)
    head[:3, :3] = cv2.Rodrigues(_pose(4)[:3])[0]
    head[:3, 3] = _pose(4)[3:]
    K, c2h = _camera()
    seat = invert_rigid(torch.as_tensor(head_motion(head, _pose(0)[3:]), dtype=torch.float32)) @ c2h
    renderer = avatar.renderer(InferenceConfig(kernels="warp"))
    truth = renderer.render_view(K, seat, SIZE, SIZE, renderer.prepare(code))["rgb"]
    still = renderer.render_view(K, c2h, SIZE, SIZE, renderer.prepare(code))["rgb"]
    image = np.frombuffer(base64.b64decode(data), np.uint8).reshape(SIZE, SIZE, 4)[..., :3]
    def psnr(a, b):
        return -10 * np.log10(np.mean((a / 255.0 - b.clamp(0, 1).numpy()) ** 2))

    assert psnr(image, truth) >= 40.0  # the last code, at the seat moved by the head's pose
    assert psnr(image, still) < psnr(image, truth) - 10  # the pose matters


def _pose(frame):
    """The sender's head: turning about y and moving sideways, frame by frame."""
    return np.array([0.0, 0.05 * frame, 0.0, 0.01 * frame, 0.0, 0.5])


async def _send(sender, frame, code):
    return sender.send(frame, frame * 33.3, _pose(frame), code.numpy())


async def _raw(sender, data):
    sender.channel.send(data)


def test_page_refuses_a_stream_not_granted_by_the_package_owner(call):
    avatar, _, _ = call
    mallory = Ed25519PrivateKey.generate()
    with _call(call, mallory, mallory) as (page, loop, sender, _):  # the roster names Mallory
        _run(loop, _send(sender, 0, torch.zeros(avatar.graph.code_dim)))
        error = page_until(page, "() => window.roundtable.error", "the refusal")
        frames = page.evaluate("() => window.roundtable.seats[0].frames")
    assert error == "call key of alice refused: its grant is not signed by the key of their " \
                    "avatar package"
    assert frames == 0
