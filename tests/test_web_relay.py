"""The relayed table (framework/inference/web/relay.py, participant.py) over real aiortc data
channels on loopback: everyone receives everyone else's code packets and nothing else; the
relay refuses a stranger, a forged packet and a replayed one, one line each in its log; and
each attack of issue 32 (a name taken without its key, malformed joins, a drop that locked the
name, a hello claiming another's slot) is refused while the honest participant joins, sends
and is received."""

from __future__ import annotations

import asyncio
import contextlib
import time
from types import SimpleNamespace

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
        async with session.post(f"{url}/join/challenge", json={"participant": "mallory"}) as r:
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


# ------------------------------------------------------------------ issue 32's attacks

@contextlib.asynccontextmanager
async def _relay(names, **options):
    """A relay for ``names`` on loopback: yields its url, the relay, the owners' keys, the
    roster, an aiohttp session and the relay's log."""
    import aiohttp
    from aiohttp import web

    from framework.inference.web.provenance import public_hex
    from framework.inference.web.relay import Relay

    keys = {n: Ed25519PrivateKey.generate() for n in names}
    roster = {n: public_hex(k) for n, k in keys.items()}
    log = []
    relay = Relay("call-9", roster, log=log.append, **options)
    runner = web.AppRunner(relay.app(), access_log=None)
    await runner.setup()
    await web.TCPSite(runner, "127.0.0.1", 0).start()
    try:
        async with aiohttp.ClientSession() as session:
            yield SimpleNamespace(url=f"http://127.0.0.1:{runner.addresses[0][1]}", relay=relay,
                                  keys=keys, roster=roster, session=session, log=log)
    finally:
        await relay.close()
        await runner.cleanup()


def _person(t, name, key=None):
    from framework.inference.web.participant import Participant

    return Participant(name, key or t.keys[name], "call-9", t.roster)


async def _until(condition, what, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"waited {timeout:g} s for {what}"
        await asyncio.sleep(0.05)


async def _exchange(sender, receiver, frames):
    """``frames`` packets from ``sender``; the ones ``receiver`` accepted from them."""
    def stream():  # the receiver's stream of the sender's current call key (after a rejoin too)
        held = receiver.streams.get(sender.name)
        return held if held is not None and held.key == sender.key else None

    await _until(lambda: stream() is not None, f"{sender.name}'s hello")
    before = stream().counts["accepted"]
    for f in frames:
        sender.send(f, 0.0, np.zeros(6), np.full(16, 0.1, np.float32))
    await _until(lambda: stream().counts["accepted"] - before + len(receiver.refusals) >=
                 len(frames), "the packets")
    return stream().counts["accepted"] - before


async def _honest(t, name, frames):
    """alice and ``name`` join, ``name`` sends ``frames`` packets: how many alice accepted, and
    what she refused."""
    alice, other = _person(t, "alice"), _person(t, name)
    await alice.join(t.session, t.url)
    await other.join(t.session, t.url)
    got = await _exchange(other, alice, range(frames))
    for p in (alice, other):
        await p.close()
    return got, alice.refusals


async def _post(t, path, body):
    async with t.session.post(f"{t.url}{path}", json=body) as r:
        return r.status, await r.text()


async def _offer():
    from aiortc import RTCConfiguration, RTCPeerConnection

    pc = RTCPeerConnection(RTCConfiguration(iceServers=[]))
    pc.createDataChannel("codes")
    await pc.setLocalDescription(await pc.createOffer())
    return pc, pc.localDescription.sdp


def _one_line(status, text, expected_status, *words):
    assert status == expected_status, text
    assert text.count("\n") == 1 and text.startswith("roundtable: error: "), text
    assert all(w in text for w in words), text


def test_a_name_is_taken_only_with_its_key():
    """Issue 32: a stranger's valid offer as ``dave`` got 200 and the real dave then 403."""
    async def run():
        async with _relay(["alice", "dave"]) as t:
            mallory = Ed25519PrivateKey.generate()
            pc, sdp = await _offer()
            status, text = await _post(t, "/join", {"participant": "dave", "sdp": sdp})
            _one_line(status, text, 400, "nonce, proof, call_key and grant")  # no proof
            forged = await _join_body(t, "dave", sdp, mallory)
            _one_line(*await _post(t, "/join", forged), 403, "proof is not signed")
            _one_line(*await _post(t, "/join", forged), 403, "used or expired")  # one use
            await pc.close()
            assert not t.relay.members
            return await _honest(t, "dave", 5)  # the real dave still joins

    got, refusals = asyncio.run(run())
    assert got == 5 and refusals == []


def json_of(answer):
    import json

    status, text = answer
    assert status == 200, text
    return json.loads(text)


def test_malformed_joins_are_one_line_400s_and_lock_no_name():
    """Issue 32: garbage SDP for a roster name was a 500 that locked the name; a list or an
    object as the name an unhandled TypeError."""
    async def run():
        async with _relay(["alice", "bob"]) as t:
            for body, words in (([1, 2], ["JSON object"]),
                                ({"participant": ["bob"], "sdp": "v=0"}, ["not list"]),
                                ({"participant": {"a": 1}, "sdp": "v=0"}, ["not dict"]),
                                ({"participant": "bob", "sdp": 7}, ["sdp is a string"])):
                _one_line(*await _post(t, "/join", body), 400, *words)
            _one_line(*await _post(t, "/join/challenge", {"participant": []}), 400, "a name")
            async with t.session.post(f"{t.url}/join", data=b"\xff{") as r:
                _one_line(r.status, await r.text(), 400, "join: the body")
            async with t.session.get(f"{t.url}/join") as r:  # aiohttp's own 405, one line too
                _one_line(r.status, await r.text(), 405, "method not allowed")
            _one_line(*await _post(t, "/join", {"participant": "bob", "sdp": "garbage"}), 400,
                      "no m=application line")
            for sdp in ("v=0\r\nm=application 9 UDP/DTLS/SCTP x\r\nc=IN\r\n",
                        "m=application 9 UDP/DTLS/SCTP webrtc-datachannel\r\na=sctp-port:x\r\n"):
                _one_line(*await _post(t, "/join", await _join_body(t, "bob", sdp)), 400,
                          "join: the SDP cannot be used")
            assert not t.relay.members  # nothing kept of them
            return await _honest(t, "bob", 3)  # the name is not locked

    assert asyncio.run(run()) == (3, [])


def test_a_dropped_participant_is_released_and_rejoins_with_the_same_key():
    """Issue 32: members were never removed, so after a drop the same person got 403 until
    the server restarted. A closed connection is released; a join that never opens its
    channel times out; a rejoin before the relay noticed the drop replaces the old one."""
    async def run():
        async with _relay(["alice", "bob"], join_timeout_s=1.0) as t:
            alice, bob = _person(t, "alice"), _person(t, "bob")
            await alice.join(t.session, t.url)
            await bob.join(t.session, t.url)
            got = [await _exchange(bob, alice, range(3))]
            await bob.close()  # a drop: the connection goes away
            await _until(lambda: [m.name for m in t.relay.members] == ["alice"], "the release")
            again = _person(t, "bob")  # the same owner's key, a fresh call key
            await again.join(t.session, t.url)
            got.append(await _exchange(again, alice, range(3)))  # frames from 0 again
            third = _person(t, "bob")  # rejoined while the relay still holds `again`
            await third.join(t.session, t.url)
            got.append(await _exchange(third, alice, range(3)))
            assert [m.name for m in t.relay.members].count("bob") == 1
            stalled, _ = await _offer()  # a proven join whose channel never opens
            json_of(await _post(t, "/join", await _join_body(t, "bob",
                                                             stalled.localDescription.sdp)))
            await _until(lambda: t.relay.members == [t.relay.members[0]], "the join timeout")
            fourth = _person(t, "bob")
            await fourth.join(t.session, t.url)
            got.append(await _exchange(fourth, alice, range(3)))
            for p in (alice, again, third, fourth, stalled):
                await p.close()
            return got, alice.refusals, t.log

    got, refusals, log = asyncio.run(run())
    assert got == [3, 3, 3, 3] and refusals == []
    assert any("bob released: its" in line for line in log)
    assert any("bob released: its channel did not open in 1 s" in line for line in log)


async def _join_body(t, name, sdp, signer=None):
    """A join of ``name`` with ``sdp``: a fresh challenge and call key, signed by ``signer``
    (the owner's key unless given)."""
    from framework.inference.web.packets import grant_message, new_call_key
    from framework.inference.web.relay import join_message

    key, signer = new_call_key(), signer or t.keys[name]
    nonce = json_of(await _post(t, "/join/challenge", {"participant": name}))["nonce"]
    return {"participant": name, "sdp": sdp, "nonce": nonce, "call_key": key.hex(),
            "proof": signer.sign(join_message("call-9", name, nonce)).hex(),
            "grant": signer.sign(grant_message("call-9", name, key)).hex()}


def test_a_participant_cannot_claim_anothers_slot():
    """Issue 32: bob re-sending his own valid hello with alice's slot made every receiver bind
    alice's slot to bob's key and refuse alice's packets (5 of 5). The relay writes hellos and
    refuses a participant's own; a receiver handed it anyway keys streams by name."""
    from framework.inference.web.packets import CodePacket, encode
    from framework.inference.web.relay import hello_message

    async def run():
        async with _relay(["alice", "bob", "carol"]) as t:
            people = {n: _person(t, n) for n in t.keys}
            for p in people.values():
                await p.join(t.session, t.url)
            alice, bob, carol = people.values()
            claim = hello_message("bob", bob.key, bob.grant, alice.slot)
            bob.channel.send(claim)  # through the relay: refused there
            carol._message(claim)  # a relay that forwards it: refused by the receiver
            as_alice = encode(CodePacket(alice.slot, 0, 0.0, (0,) * 6, np.zeros(16)), bob.key,
                              "call-9")
            bob.channel.send(as_alice)  # bob's packet for alice's slot
            got = await _exchange(alice, carol, range(5))
            for p in people.values():
                await p.close()
            return got, carol.refusals, t.log

    got, refusals, log = asyncio.run(run())
    assert got == 5  # every one of alice's packets accepted
    assert refusals == ["hello refused: bob's slot is 1, not 0"]
    assert any("relay: bob: hello refused: hellos come from the relay" in line for line in log)
    assert any("relay: bob: 88 bytes for slot 0 (its slot is 1)" in line for line in log)
