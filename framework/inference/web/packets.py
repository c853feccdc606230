"""The per-frame code packet of the browser path: ``{frame, time, pose (6), code}``, MACed.

Why this small: on the browser path a frame is its code, so a frame costs ``56 + 2C`` bytes
(88 for the 16-number code, 160 for MediaPipe's 52 blendshapes) instead of a video frame.

Layout, little-endian: ``b"R"``, version (1), participant slot (u8), code size ``C`` (u8),
frame number (u32), sender time in ms (f64), head pose (6 x f32: axis-angle rotation and
translation of the head in the camera), normalised code (``C`` x f16: the page's renderer
input), then a 16-byte tag: HMAC-SHA256 under the call key of the call id and everything before
the tag, truncated to 128 bits.

The call key is per sender and per call, and bound to the sender's identity by a *key grant*:
the owner's Ed25519 signature (the key that signed their package, provenance.py) over
``{call, participant, mac_key_sha256}``. A receiver that verified the package verifies the
grant with the same public key, so a key made by anyone else, or for another call, is refused.

The relay forwards a receiver's packets of a few milliseconds as one *bundle* (``b"B"``, a
count, then each packet after its length byte): one data-channel message per receiver and tick
instead of one per packet, which is what a relayed message costs (bench/web_table.py).

A receiver (:class:`CodeStream`) keeps the newest frame: a packet whose tag does not verify is
*forged*; one whose frame number it has already accepted is *replayed*; an older unseen one is
*late* and dropped, the last code held -- the rule the video path follows for late frames.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import struct
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from framework.core.errors import InputError

MAGIC, VERSION, BUNDLE = b"R", 1, b"B"
_HEAD = struct.Struct("<1sBBBId6f")
TAG_BYTES = 16
#: the issue's budget per frame
MAX_PACKET = 200
#: accepted frame numbers remembered to tell a replay from a late packet
_WINDOW = 256


@dataclass(frozen=True)
class CodePacket:
    participant: int
    frame: int
    time_ms: float
    pose: Tuple[float, ...]
    code: np.ndarray


def new_call_key() -> bytes:
    return secrets.token_bytes(32)


def _tag(key: bytes, call: str, body: bytes) -> bytes:
    return hmac.new(key, call.encode() + b"\0" + body, hashlib.sha256).digest()[:TAG_BYTES]


def encode(packet: CodePacket, key: bytes, call: str) -> bytes:
    """The packet's bytes (module docstring), tagged under ``key`` for ``call``."""
    code = np.asarray(packet.code, np.float32)
    if len(packet.pose) != 6 or not 0 < len(code) < 256:
        raise InputError(f"code packet: a pose of 6 numbers and a code of 1-255, got "
                         f"{len(packet.pose)} and {len(code)}")
    body = _HEAD.pack(MAGIC, VERSION, packet.participant, len(code), packet.frame,
                      packet.time_ms, *packet.pose) + code.astype("<f2").tobytes()
    return body + _tag(key, call, body)


def decode(data: bytes, key: bytes, call: str) -> CodePacket:
    """A verified packet, or an :class:`InputError` naming why it is refused."""
    if len(data) < _HEAD.size + TAG_BYTES or data[:1] != MAGIC:
        raise InputError("code packet refused: not a Roundtable code packet")
    magic, version, participant, c, frame, time_ms, *pose = _HEAD.unpack_from(data)
    if version != VERSION or len(data) != _HEAD.size + 2 * c + TAG_BYTES:
        raise InputError(f"code packet refused: version {version}, {len(data)} bytes for a "
                         f"code of {c}")
    body, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
    if not hmac.compare_digest(tag, _tag(key, call, body)):
        raise InputError(f"code packet refused: forged (its tag does not verify under "
                         f"participant {participant}'s call key)")
    code = np.frombuffer(body, "<f2", count=c, offset=_HEAD.size).astype(np.float32)
    return CodePacket(participant, frame, time_ms, tuple(pose), code)


def bundle(packets: List[bytes]) -> bytes:
    """Packets (each at most :data:`MAX_PACKET` bytes, at most 255) as one message."""
    return BUNDLE + bytes([len(packets)]) + b"".join(bytes([len(p)]) + p for p in packets)


def unbundle(data: bytes) -> List[bytes]:
    """The packets of a bundle, or an :class:`InputError` when it is malformed."""
    if data[:1] != BUNDLE or len(data) < 2:
        raise InputError("code bundle refused: not a bundle of code packets")
    out, at = [], 2
    for _ in range(data[1]):
        size = data[at] if at < len(data) else 0
        out.append(data[at + 1:at + 1 + size])
        at += 1 + size
        if size == 0 or at > len(data):
            raise InputError("code bundle refused: a packet runs past its end")
    if at != len(data):
        raise InputError("code bundle refused: bytes after its last packet")
    return out


# ------------------------------------------------------------------ the key grant

def grant_message(call: str, participant: str, key: bytes) -> bytes:
    """What the owner signs to bind a call key to their identity (canonical JSON)."""
    return json.dumps({"call": call, "participant": participant,
                       "mac_key_sha256": hashlib.sha256(key).hexdigest()},
                      sort_keys=True, separators=(",", ":")).encode()


def check_grant(public_key: str, call: str, participant: str, key: bytes,
                signature: bytes) -> None:
    """Refuse (one line) a call key whose grant the participant's key did not sign."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    try:
        Ed25519PublicKey.from_public_bytes(bytes.fromhex(public_key)).verify(
            signature, grant_message(call, participant, key))
    except (InvalidSignature, ValueError):
        raise InputError(f"call key of {participant!r} refused: its grant is not signed by "
                         "the key of their avatar package") from None


# ------------------------------------------------------------------ the receiver

@dataclass
class CodeStream:
    """One sender's packets as a receiver sees them: the newest code held, refusals counted."""

    key: bytes
    call: str
    last: Optional[CodePacket] = None
    counts: Dict[str, int] = field(default_factory=lambda: {
        "accepted": 0, "late": 0, "replayed": 0, "forged": 0})
    refusals: List[str] = field(default_factory=list)
    _seen: List[int] = field(default_factory=list)

    def receive(self, data: bytes) -> str:
        """``accepted``, ``late``, ``replayed`` or ``forged``; the held code is ``last``."""
        try:
            packet = decode(data, self.key, self.call)
        except InputError as err:
            return self._refuse("forged", str(err))
        if packet.frame in self._seen:
            return self._refuse("replayed", f"code packet refused: replayed (frame "
                                            f"{packet.frame} was already received)")
        if self.last is not None and packet.frame < self.last.frame:
            self.counts["late"] += 1  # dropped, the last code held (as the video path)
            return "late"
        self.last = packet
        self._seen = (self._seen + [packet.frame])[-_WINDOW:]
        self.counts["accepted"] += 1
        return "accepted"

    def _refuse(self, kind: str, reason: str) -> str:
        self.counts[kind] += 1
        self.refusals.append(reason)
        return kind
