"""The relayed table (framework/inference/web/relay.py, participant.py) over real aiortc data
channels on loopback: everyone receives everyone else's code packets and nothing else; the
relay refuses a stranger, a forged packet and a replayed one, one line each in its log."""

from __future__ import annotations

import asyncio

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey


async def _table(names, frames, log):
    import aiohttp
    from aiohttp import web

    from framework.inference.web.packets import CodePacket, encode
    from framework.inference.web.participant import Participant
    from framework.inference.web.provenance import public_hex
    from framework.inference.web.relay import Relay

    keys = {n: Ed25519PrivateKey.generate() for n in names}
    roster = {n: public_hex(k) for n, k in keys.items()}
    relay = Relay("call-7", roster, log=log.append)
    runner = web.AppRunner(relay.app(), access_log=None)
    await runner.setup()
    await web.TCPSite(runner, "127.0.0.1", 0).start()
    url = f"http://127.0.0.1:{runner.addresses[0][1]}"
    people = [Participant(n, keys[n], "call-7", roster) for n in names]
    async with aiohttp.ClientSession() as session:
        for p in people:
            await p.join(session, url)
        async with session.post(f"{url}/join", json={"participant": "mallory", "sdp": ""}) as r:
            stranger = r.status
        await asyncio.sleep(0.5)  # the hellos
        sizes = set()
        for f in range(frames):
            for p in people:
                sizes.add(p.send(f, f * 33.3, np.zeros(6), np.full(16, 0.1 * f, np.float32)))
            await asyncio.sleep(0.02)
        bob = people[1]
        forged = bytearray(encode(CodePacket(bob.slot, frames, 0.0, (0,) * 6, np.zeros(16)),
                                  bob.key, "call-7"))
        forged[-1] ^= 1
        bob.channel.send(bytes(forged))
        replay = encode(CodePacket(bob.slot, 0, 0.0, (0,) * 6, np.zeros(16)), bob.key, "call-7")
        bob.channel.send(replay)
        await asyncio.sleep(1.0)
        received = {p.name: p.received() for p in people}
        held = {p.name: {s: st.last.frame for s, st in p.streams.items()} for p in people}
        for p in people:
            await p.close()
    await relay.close()
    await runner.cleanup()
    return stranger, sizes, received, held, relay


def test_every_participant_receives_every_other_and_the_relay_refuses_forgeries():
    log = []
    names = ["alice", "bob", "carol"]
    stranger, sizes, received, held, relay = asyncio.run(_table(names, 5, log))
    assert stranger == 403
    assert sizes == {88}  # 56 + 2 x 16 bytes per frame
    for name in names:
        assert received[name] == {other: 5 for other in names if other != name}
        assert set(held[name].values()) == {4}  # the newest frame held
    assert relay.packets_out == 3 * 2 * 5  # each packet to the 2 others, the forgeries to none
    assert relay.messages_out < relay.packets_out  # bundled
    assert relay.refused == 2
    assert any("bob: code packet refused: forged" in line for line in log)
    assert any("bob: code packet refused: replayed (frame 0" in line for line in log)


def test_bundles_round_trip_and_malformed_ones_are_refused():
    import pytest

    from framework.core.errors import InputError
    from framework.inference.web.packets import bundle, unbundle

    packets = [bytes([i]) * (40 + i) for i in range(1, 4)]
    assert unbundle(bundle(packets)) == packets
    data = bundle(packets)
    for bad, reason in ((data[:-1], "runs past its end"), (data + b"x", "bytes after"),
                        (b"R" + data[1:], "not a bundle")):
        with pytest.raises(InputError, match=reason):
            unbundle(bad)
