"""The table's relay: participants' code packets in, everyone else's out; it never renders.

Why: on the browser path each receiver renders the others from their packages, so the server's
work per frame is a few hundred bytes per participant -- what the issue asks to stay flat as
participants join (measured by bench/web_table.py).

Admission proves the key before a name is taken (issue 32): a participant asks ``POST
/join/challenge`` for a one-use nonce, signs :func:`join_message` with the key that signed its
package (the roster's key of its name) and sends ``POST /join`` its name, an SDP offer
carrying a data channel ``codes``, the nonce, that signature, and its call key with the key
grant (packets.py). Only when the signature and the grant verify is the name taken; a second proven
join of the same name (a rejoin after a drop the relay has not noticed yet) replaces the
first. A join without a name is a *listener* (a page): it receives and sends nothing. Slots are
the relay's, bound to the name: the ``k``-th name of the sorted roster is slot ``k``
(:func:`slot_of`), so every receiver derives a sender's slot from its verified identity, and the
hello (name, slot, call key, grant) that tells receivers a sender's key is written by the relay
from the proven join -- a participant's own hello is refused, never forwarded.

Every packet is checked -- size, slot, tag, replay -- with the same
:class:`~framework.inference.web.packets.CodeStream` a receiver uses, and queued for every
other member (late ones too: each receiver applies its own order); every ``tick_ms`` each
receiver's queue goes out as one bundle (packets.py), so the relay sends one message per
receiver and tick, not one per packet and receiver. A member is released when its connection
closes or fails (aiortc's ICE consent checks end a dropped one) or when its channel has not
opened ``join_timeout_s`` after its join, so the same key can join again.
A refusal is one line in the log (``log``) and the packet goes nowhere; a malformed join is an
HTTP 400 and a refused one a 403, one line each, and nothing of it is kept. Receivers check
again: the relay holds the call keys, so a receiver that does not trust it must not trust its
MACs either (docs/live.md).
"""

from __future__ import annotations

import asyncio
import json
import secrets
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence

from aiohttp import web
from aiortc import RTCConfiguration, RTCPeerConnection, RTCSessionDescription

from framework.core.errors import InputError
from framework.core.jsonread import parse_json
from framework.inference.door import one_line, one_line_errors, unusable_sdp
from framework.inference.web.packets import MAX_PACKET, CodeStream, bundle, check_grant

#: an offer is a few kB; a hello a few hundred bytes
MAX_BODY = 64 * 1024
MAX_HELLO = 4096
#: a challenge's life, and how many may wait at once (each is 16 bytes and a name)
CHALLENGE_S = 30.0
MAX_CHALLENGES = 256
#: listeners (pages) at once
MAX_LISTENERS = 16


def slot_of(roster: Sequence[str], name: str) -> int:
    """The slot of ``name``: its index in the sorted roster (the same for every receiver)."""
    return sorted(roster).index(name)


def join_message(call: str, participant: str, nonce: str) -> bytes:
    """What a participant signs with its package's key to take its name (canonical JSON; its
    keys differ from the grant's, packets.grant_message, so neither signs the other)."""
    return json.dumps({"call": call, "join_nonce": nonce, "participant": participant},
                      sort_keys=True, separators=(",", ":")).encode()


def _verify(public_key: str, signature: bytes, message: bytes) -> bool:
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    try:
        Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_key)).verify(signature, message)
        return True
    except (InvalidSignature, ValueError):
        return False


@dataclass(eq=False)
class Member:
    """One connection: a proven participant (``slot`` set) or a listener (``name`` None)."""

    name: Optional[str]
    slot: Optional[int]
    pc: RTCPeerConnection
    channel: Optional[object] = None
    hello: Optional[str] = None
    stream: Optional[CodeStream] = None
    #: releases it when its channel has not opened in time
    timer: Optional[asyncio.Future] = None

    @property
    def label(self) -> str:
        return self.name if self.name is not None else "a listener"


class _Refused(Exception):
    """A join refused: the HTTP status and its one line."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@dataclass
class Relay:
    """One call: ``roster`` names each participant's public key (hex)."""

    call: str
    roster: Dict[str, str]
    log: Callable[[str], None] = print
    #: how long accepted packets wait to go out together (at most 255 per bundle)
    tick_ms: float = 5.0
    #: a member whose channel is not open this long after its join is released
    join_timeout_s: float = 30.0
    members: List[Member] = field(default_factory=list)
    bytes_in: int = 0
    packets_in: int = 0
    #: code packets forwarded (hellos not counted), and the bundles that carried them
    packets_out: int = 0
    messages_out: int = 0
    refused: int = 0
    #: members released after their connection closed, failed or never opened
    released: int = 0
    _outbox: Dict[Member, List[bytes]] = field(default_factory=dict)
    _challenges: Dict[str, tuple] = field(default_factory=dict)
    _ticker: Optional[asyncio.Task] = None

    def app(self) -> web.Application:
        """The relay alone on an app of its own."""
        app = web.Application(middlewares=[one_line_errors], client_max_size=MAX_BODY)
        self.routes(app)
        return app

    def routes(self, app: web.Application) -> None:
        """``GET /join/call`` (the call id and roster a sender proves itself against: what
        the page is told too), ``POST /join/challenge`` and ``POST /join`` on ``app`` (its
        own, or task=serve's beside the video path), the tick started with the app and every
        member closed when it shuts down."""
        app.router.add_get("/join/call", self._call)
        app.router.add_post("/join/challenge", self._challenge)
        app.router.add_post("/join", self._join)

        async def start(_):
            self.log(f"relay: call {self.call}, roster {', '.join(self.roster) or '(empty)'}"
                     f" (POST /join)")
            self._ticker = asyncio.create_task(self._flush_every_tick())

        async def stop(_):
            await self.close()

        app.on_startup.append(start)
        app.on_shutdown.append(stop)

    async def _flush_every_tick(self) -> None:
        while True:
            await asyncio.sleep(self.tick_ms / 1e3)
            for member in list(self.members):
                queue = self._outbox.pop(member, None)
                while queue and _open(member):
                    member.channel.send(bundle(queue[:255]))
                    self.packets_out += len(queue[:255])
                    self.messages_out += 1
                    queue = queue[255:]

    # -- admission
    async def _call(self, request) -> web.Response:
        return web.json_response({"call": self.call, "roster": self.roster})

    async def _challenge(self, request) -> web.Response:
        try:
            body = await self._body(request)
            name = body.get("participant")
            self._expect(name)
        except _Refused as err:
            return one_line(err.status, str(err))
        now = time.monotonic()
        self._challenges = {n: c for n, c in self._challenges.items() if c[1] > now}
        if len(self._challenges) >= MAX_CHALLENGES:
            return one_line(503, f"join: {MAX_CHALLENGES} challenges are waiting; try again "
                                 f"in {CHALLENGE_S:.0f} s")
        nonce = secrets.token_hex(16)
        self._challenges[nonce] = (name, now + CHALLENGE_S)
        return web.json_response({"nonce": nonce, "call": self.call})

    async def _body(self, request) -> dict:
        try:
            body = parse_json(await request.read(), "join: the body", MAX_BODY)
        except InputError as err:
            raise _Refused(400, str(err)) from None
        if not isinstance(body, dict):
            raise _Refused(400, "join: expected a JSON object")
        return body

    def _expect(self, name) -> None:
        if not isinstance(name, str):
            raise _Refused(400, f"join: the participant is a name (a string), not "
                                f"{type(name).__name__}")
        if name not in self.roster:
            self.log(f"relay: refused {name[:64]!r}: not in the call's roster")
            raise _Refused(403, f"{name[:64]!r} is not expected at this table")

    def _proven(self, body: dict) -> tuple:
        """The proven join's name (a roster name: :meth:`_join` checked it), call key and
        grant, or :class:`_Refused`."""
        name = body["participant"]
        fields = {k: body.get(k) for k in ("nonce", "proof", "call_key", "grant")}
        try:
            proof, key, grant = (bytes.fromhex(fields[k]) for k in ("proof", "call_key", "grant"))
            if not isinstance(fields["nonce"], str):
                raise TypeError
        except (TypeError, ValueError):
            raise _Refused(400, f"join: {name} needs nonce, proof, call_key and grant as hex "
                                "strings (POST /join/challenge first)") from None
        challenge = self._challenges.pop(fields["nonce"], None)
        if challenge is None or challenge[0] != name or challenge[1] < time.monotonic():
            raise _Refused(403, f"join: {name}'s nonce is not one this relay gave them, or it "
                                "was used or expired (POST /join/challenge first)")
        if not _verify(self.roster[name], proof, join_message(self.call, name, fields["nonce"])):
            self.log(f"relay: refused {name!r}: the join is not signed by their package's key")
            raise _Refused(403, f"join: {name}'s proof is not signed by the key of their avatar "
                                "package")
        try:
            check_grant(self.roster[name], self.call, name, key, grant)
        except InputError as err:
            raise _Refused(403, f"join: {err}") from None
        return name, key, grant

    async def _join(self, request) -> web.Response:
        try:
            body = await self._body(request)
            if not isinstance(body.get("sdp"), str):
                raise _Refused(400, "join: expected {participant, sdp, nonce, proof, call_key, "
                                    "grant}, or {sdp} to listen; the sdp is a string")
            if body.get("participant") is not None:
                self._expect(body["participant"])
            if not any(line.startswith("m=application") for line in body["sdp"].splitlines()):
                raise _Refused(400, "join: the offer has no m=application line (the data "
                                    "channel 'codes')")
            proven = self._proven(body) if body.get("participant") is not None else None
            if proven is None and sum(m.name is None for m in self.members) >= MAX_LISTENERS:
                raise _Refused(503, f"join: {MAX_LISTENERS} listeners at most")
        except _Refused as err:
            return one_line(err.status, str(err))
        pc = RTCPeerConnection(RTCConfiguration(iceServers=[]))
        if proven is None:
            member = Member(None, None, pc)
        else:
            name, key, grant = proven
            slot = slot_of(self.roster, name)
            member = Member(name, slot, pc, hello=hello_message(name, key, grant, slot),
                            stream=CodeStream(key, self.call))
        pc.on("datachannel", lambda channel: self._attach(member, channel))
        try:
            await pc.setRemoteDescription(RTCSessionDescription(body["sdp"], "offer"))
            await pc.setLocalDescription(await pc.createAnswer())
        except Exception as err:  # noqa: BLE001 (aiortc's parser fails in many ways)
            await pc.close()
            return unusable_sdp("join", err)
        for old in [m for m in self.members if member.name is not None and m.name == member.name]:
            self.log(f"relay: {old.name} joined again; the earlier connection is closed")
            await self._release(old, None)
        self.members.append(member)
        self._watch(member)
        if member.hello is not None:
            for other in self.members:  # before any packet of theirs, on the same channels
                if other is not member and _open(other):
                    other.channel.send(member.hello)
        return web.json_response({"sdp": pc.localDescription.sdp, "slot": member.slot})

    def _watch(self, member: Member) -> None:
        async def state():
            if member.pc.connectionState in ("failed", "closed"):
                await self._release(member, f"its connection {member.pc.connectionState}")

        async def deadline():
            await asyncio.sleep(self.join_timeout_s)
            if not _open(member):
                await self._release(member, f"its channel did not open in "
                                            f"{self.join_timeout_s:g} s")

        member.pc.on("connectionstatechange", state)
        member.timer = asyncio.ensure_future(deadline())

    async def _release(self, member: Member, why: Optional[str]) -> None:
        """``member`` out of the call (its name free again); ``why`` None: replaced."""
        if member not in self.members:
            return
        self.members.remove(member)
        self._outbox.pop(member, None)
        if member.timer is not None and member.timer is not asyncio.current_task():
            member.timer.cancel()
        if why is not None:
            self.released += 1
            self.log(f"relay: {member.label} released: {why}")
        await member.pc.close()

    def _attach(self, member: Member, channel) -> None:
        member.channel = channel
        for other in self.members:  # the hellos so far, so a late joiner can verify them
            if other is not member and other.hello is not None:
                channel.send(other.hello)
        channel.on("message", lambda message: self._message(member, message))
        channel.on("close", lambda: asyncio.ensure_future(
            self._release(member, "its channel closed")))

    # -- packets
    def _message(self, member: Member, message) -> None:
        if isinstance(message, str):
            reason = "hello refused: hellos come from the relay, written from the proven join"
        else:
            self.packets_in += 1
            self.bytes_in += len(message)
            reason = None
            if member.stream is None:
                reason = "a listener sends no code packets"
            elif len(message) > MAX_PACKET or message[2:3] != bytes([member.slot]):
                reason = (f"{len(message)} bytes for slot "
                          f"{message[2] if len(message) > 2 else '?'} (its slot is {member.slot})")
            else:
                status = member.stream.receive(message)
                if status in ("forged", "replayed"):
                    reason = member.stream.refusals[-1]
        if reason is not None:
            self.refused += 1
            self.log(f"relay: {member.label}: {reason}")
            return
        for other in self.members:  # into every other open member's queue for the next tick
            if other is not member and _open(other):
                self._outbox.setdefault(other, []).append(message)

    async def close(self) -> None:
        if self._ticker is not None:
            self._ticker.cancel()
        members, self.members = list(self.members), []
        for member in members:
            if member.timer is not None:
                member.timer.cancel()
        await asyncio.gather(*(m.pc.close() for m in members))


def _open(member: Member) -> bool:
    return member.channel is not None and member.channel.readyState == "open"


def hello_message(name: str, key: bytes, grant: bytes, slot: int) -> str:
    """A participant's hello, written by the relay (each receiver checks its grant and that
    ``slot`` is :func:`slot_of` the name)."""
    return json.dumps({"participant": name, "slot": slot, "call_key": key.hex(),
                       "grant": grant.hex()})
