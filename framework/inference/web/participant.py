"""A participant of the relayed table in Python: sends its code packets, receives everyone's.

Why in Python: the sender side of the browser path is the live path without the render
(detect -> pose -> code, framework/inference/live.py), and a table of 8 measured on one
2-core machine cannot hold 8 browsers rendering in SwiftShader; receivers here check exactly
what a page checks (the grant against the roster key, then tag, replay and order per packet).
Streams are keyed by the sender's verified name, and a packet's slot byte is read as the name
whose roster slot it is (relay.slot_of), never as whatever slot a hello claims.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field
from typing import Dict, Optional

from aiortc import RTCConfiguration, RTCPeerConnection, RTCSessionDescription

from framework.core.errors import InputError
from framework.core.jsonread import parse_json
from framework.inference.web.packets import (CodePacket, CodeStream, check_grant, encode,
                                             grant_message, new_call_key, unbundle)
from framework.inference.web.relay import MAX_HELLO, join_message, slot_of


@dataclass
class Participant:
    """``name`` at ``call``, signing its call key's grant with ``owner_key`` (Ed25519)."""

    name: str
    owner_key: object
    call: str
    roster: Dict[str, str]
    slot: Optional[int] = None
    #: each other participant's stream, by their verified name
    streams: Dict[str, CodeStream] = field(default_factory=dict)
    refusals: list = field(default_factory=list)
    #: per accepted packet: its sender time (wall clock, ms) to now
    latency_ms: list = field(default_factory=list)
    bytes_sent: int = 0
    packets_sent: int = 0

    def __post_init__(self):
        self.key = new_call_key()
        self.grant = self.owner_key.sign(grant_message(self.call, self.name, self.key))
        self.pc = RTCPeerConnection(RTCConfiguration(iceServers=[]))
        self.channel = self.pc.createDataChannel("codes")
        self.channel.on("message", self._message)

    async def join(self, session, url: str, query: str = "") -> None:
        """Prove the key (the relay's challenge, signed), offer, join, wait for the channel
        (``session``: an aiohttp client; ``query``: e.g. ``?token=...`` off loopback)."""
        opened = asyncio.Event()
        self.channel.on("open", opened.set)
        await self.pc.setLocalDescription(await self.pc.createOffer())
        nonce = (await self._post(session, f"{url}/join/challenge{query}",
                                  {"participant": self.name}))["nonce"]
        answer = await self._post(session, f"{url}/join{query}", {
            "participant": self.name, "sdp": self.pc.localDescription.sdp, "nonce": nonce,
            "proof": self.owner_key.sign(join_message(self.call, self.name, nonce)).hex(),
            "call_key": self.key.hex(), "grant": self.grant.hex()})
        self.slot = answer["slot"]
        await self.pc.setRemoteDescription(RTCSessionDescription(answer["sdp"], "answer"))
        await asyncio.wait_for(opened.wait(), 30)

    async def _post(self, session, url: str, body: dict) -> dict:
        async with session.post(url, json=body) as r:
            if r.status != 200:
                raise InputError(f"{self.name}: the relay refused to join: "
                                 f"{(await r.text()).strip()}")
            return await r.json()

    def send(self, frame: int, time_ms: float, pose, code) -> int:
        """One frame's packet; its size in bytes."""
        data = encode(CodePacket(self.slot, frame, time_ms, tuple(pose), code), self.key,
                      self.call)
        self.channel.send(data)
        self.bytes_sent += len(data)
        self.packets_sent += 1
        return len(data)

    def _message(self, message) -> None:
        if isinstance(message, str):
            self._hello(message)
            return
        try:
            packets = unbundle(message)
        except InputError as err:
            self.refusals.append(str(err))
            return
        names = sorted(self.roster)
        for packet in packets:
            slot = packet[2] if len(packet) > 2 else len(names)
            stream = self.streams.get(names[slot]) if slot < len(names) else None
            if stream is None:
                self.refusals.append("a code packet from a participant without a verified hello")
            else:
                status = stream.receive(packet)
                if status in ("forged", "replayed"):
                    self.refusals.append(stream.refusals[-1])
                elif status == "accepted":  # sender and receiver share this machine's clock
                    self.latency_ms.append(time.time() * 1e3 - stream.last.time_ms)

    def _hello(self, message: str) -> None:
        """A sender's call key, by name: the grant checked, the slot the name's own; a new key
        for a name (a rejoin) replaces its stream, the same key again changes nothing."""
        try:
            hello = parse_json(message.encode(), "hello", MAX_HELLO)
            name, key = hello["participant"], bytes.fromhex(hello["call_key"])
            check_grant(self.roster[name], self.call, name, key, bytes.fromhex(hello["grant"]))
            if hello["slot"] != slot_of(self.roster, name):
                raise InputError(f"{name}'s slot is {slot_of(self.roster, name)}, not "
                                 f"{hello['slot']!r}")
        except (InputError, KeyError, TypeError, ValueError) as err:
            self.refusals.append(f"hello refused: {err}")
            return
        if name not in self.streams or self.streams[name].key != key:
            self.streams[name] = CodeStream(key, self.call)

    def received(self) -> Dict[str, int]:
        """Accepted packets per other participant's name."""
        return {name: st.counts["accepted"] for name, st in self.streams.items()}

    async def close(self) -> None:
        await self.pc.close()
