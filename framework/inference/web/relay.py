"""The table's relay: participants' code packets in, everyone else's out; it never renders.

Why: on the browser path each receiver renders the others from their packages, so the server's
work per frame is a few hundred bytes per participant -- what the issue asks to stay flat as
participants join (measured by bench/web_table.py).

Each participant opens one WebRTC peer connection (``POST /join`` with its name and an SDP
offer carrying a data channel ``codes``) and gets a slot. On the channel it first sends its
*hello* (JSON: its call key and the key grant, packets.py), then binary code packets. The relay
checks the grant against the participant's key in the roster (the keys of their verified
packages), then every packet -- size, slot, tag, replay -- with the same
:class:`~framework.inference.web.packets.CodeStream` a receiver uses, and queues accepted
packets for every other participant (late ones too: each receiver applies its own order);
every ``tick_ms`` each receiver's queue goes out as one bundle (packets.py), so the relay
sends one message per receiver and tick, not one per packet and receiver.
A refusal is one line in the log (``log``) and the packet goes nowhere. Receivers check again:
the relay holds the call keys, so a receiver that does not trust it must not trust its MACs
either (docs/live.md).
"""

from __future__ import annotations

import asyncio
import json
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

from aiohttp import web
from aiortc import RTCConfiguration, RTCPeerConnection, RTCSessionDescription

from framework.core.errors import InputError
from framework.core.jsonread import parse_json
from framework.inference.web.packets import MAX_PACKET, CodeStream, bundle, check_grant

#: an offer is a few kB; a hello a few hundred bytes
MAX_BODY = 64 * 1024
MAX_HELLO = 4096


@dataclass
class Member:
    name: str
    slot: int
    pc: RTCPeerConnection
    channel: Optional[object] = None
    hello: Optional[str] = None
    stream: Optional[CodeStream] = None


@dataclass
class Relay:
    """One call: ``roster`` names each participant's public key (hex)."""

    call: str
    roster: Dict[str, str]
    log: Callable[[str], None] = print
    #: how long accepted packets wait to go out together (at most 255 per bundle)
    tick_ms: float = 5.0
    members: List[Member] = field(default_factory=list)
    bytes_in: int = 0
    packets_in: int = 0
    #: code packets forwarded (hellos not counted), and the bundles that carried them
    packets_out: int = 0
    messages_out: int = 0
    refused: int = 0
    _outbox: Dict[int, List[bytes]] = field(default_factory=dict)
    _ticker: Optional[asyncio.Task] = None

    def app(self) -> web.Application:
        """The relay alone on an app of its own."""
        app = web.Application(client_max_size=MAX_BODY)
        self.routes(app)
        return app

    def routes(self, app: web.Application) -> None:
        """``POST /join`` on ``app`` (its own, or task=serve's beside the video path), the
        tick started with the app and every member closed when it shuts down."""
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
            for member in self.members:
                queue = self._outbox.pop(member.slot, None)
                while queue and member.channel is not None and member.channel.readyState == "open":
                    member.channel.send(bundle(queue[:255]))
                    self.packets_out += len(queue[:255])
                    self.messages_out += 1
                    queue = queue[255:]

    async def _join(self, request) -> web.Response:
        try:
            body = parse_json(await request.read(), "join: the body", MAX_BODY)
            name, sdp = body["participant"], body["sdp"]
        except (InputError, KeyError, TypeError) as err:
            raise web.HTTPBadRequest(reason=f"join: expected {{participant, sdp}} ({err})")
        if name not in self.roster or any(m.name == name for m in self.members):
            self.log(f"relay: refused {name!r}: not in the call's roster, or already joined")
            raise web.HTTPForbidden(reason=f"{name!r} is not expected at this table")
        pc = RTCPeerConnection(RTCConfiguration(iceServers=[]))
        member = Member(name, len(self.members), pc)
        self.members.append(member)
        pc.on("datachannel", lambda channel: self._attach(member, channel))
        await pc.setRemoteDescription(RTCSessionDescription(sdp, "offer"))
        await pc.setLocalDescription(await pc.createAnswer())
        return web.json_response({"sdp": pc.localDescription.sdp, "slot": member.slot})

    def _attach(self, member: Member, channel) -> None:
        member.channel = channel
        for other in self.members:  # the hellos so far, so a late joiner can verify them
            if other is not member and other.hello is not None:
                channel.send(other.hello)
        channel.on("message", lambda message: self._message(member, message))

    def _message(self, member: Member, message) -> None:
        if isinstance(message, str):
            self._hello(member, message)
            return
        self.packets_in += 1
        self.bytes_in += len(message)
        reason = None
        if member.stream is None:
            reason = "a code packet before its hello"
        elif len(message) > MAX_PACKET or message[2:3] != bytes([member.slot]):
            reason = f"{len(message)} bytes for slot {message[2] if len(message) > 2 else '?'}"
        else:
            status = member.stream.receive(message)
            if status in ("forged", "replayed"):
                reason = member.stream.refusals[-1]
        if reason is not None:
            self.refused += 1
            self.log(f"relay: {member.name}: {reason}")
            return
        self._forward(member, message)

    def _hello(self, member: Member, message: str) -> None:
        try:
            hello = parse_json(message.encode(), "hello", MAX_HELLO)
            key = bytes.fromhex(hello["call_key"])
            check_grant(self.roster[member.name], self.call, member.name, key,
                        bytes.fromhex(hello["grant"]))
        except (InputError, KeyError, TypeError, ValueError) as err:
            self.refused += 1
            self.log(f"relay: {member.name}: hello refused: {err}")
            return
        member.hello, member.stream = message, CodeStream(key, self.call)
        self._forward(member, message)

    def _forward(self, sender: Member, message) -> None:
        """A hello now; a packet into every other open member's queue for the next tick."""
        for other in self.members:
            if other is sender or other.channel is None or other.channel.readyState != "open":
                continue
            if isinstance(message, str):
                other.channel.send(message)
            else:
                self._outbox.setdefault(other.slot, []).append(message)

    async def close(self) -> None:
        if self._ticker is not None:
            self._ticker.cancel()
        await asyncio.gather(*(m.pc.close() for m in self.members))


def hello_message(name: str, key: bytes, grant: bytes, slot: int) -> str:
    """A participant's hello (the relay and each receiver check its grant)."""
    return json.dumps({"participant": name, "slot": slot, "call_key": key.hex(),
                       "grant": grant.hex()})
