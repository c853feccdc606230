"""One participant's camera (or clip) into a relayed call: the live path without the render.

Why its own module: the host of ``task=serve`` (``serve.me``) and a second machine's ``task=join``
send the same way, and bench/serve_latency.py measures exactly that sender. Each frame the
source delivers is offered to a one-frame mailbox (the newest wins: a frame that arrives while
the previous one is estimated replaces the waiting one, counted ``dropped``, as the video path
drops late frames); the sender's thread runs detect -> pose -> code (``LiveStream.estimate``)
on it and hands the code packet to the participant's data channel on the event loop. Before
any long work the owner's key is checked against the call's roster (:func:`check_owner`), so a
wrong name or key is one line, not a refused join after the avatar has loaded.
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Dict, Optional, Tuple

import numpy as np

from framework.core.errors import InputError
from framework.core.jsonread import parse_json
from framework.inference.web.participant import Participant
from framework.inference.web.provenance import public_hex
from framework.inference.webrtc import Arrival, Mailbox

#: the call's id and roster are a few hundred bytes per participant
MAX_CALL = 64 * 1024


def pose_vector(head_to_camera) -> np.ndarray:
    """What a packet carries of the head's pose: axis-angle rotation and translation (6)."""
    import cv2

    rotation = cv2.Rodrigues(np.asarray(head_to_camera[:3, :3], np.float64))[0].ravel()
    return np.concatenate([rotation, np.asarray(head_to_camera[:3, 3], np.float64)])


def split_url(url: str) -> Tuple[str, str]:
    """``http://host:port/?token=...`` (as task=serve prints it) -> (base, query)."""
    base, _, query = url.partition("?")
    return base.rstrip("/"), f"?{query}" if query else ""


async def fetch_call(url: str, where: str) -> Tuple[str, Dict[str, str]]:
    """The running call's id and roster (``GET /join/call``), or one line saying why not."""
    import aiohttp

    base, query = split_url(url)
    try:
        async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=10)) as session:
            async with session.get(f"{base}/join/call{query}") as reply:
                data = await reply.content.read(MAX_CALL + 1)
                if reply.status != 200:
                    raise InputError(f"{where}={url}: the server answered {reply.status} "
                                     f"({data[:200].decode(errors='replace').strip()}); is "
                                     "it task=serve with serve.relay=true (and, off "
                                     "loopback, the token in the URL)?")
    except (aiohttp.ClientError, asyncio.TimeoutError, OSError) as err:
        raise InputError(f"{where}={url}: the call cannot be reached "
                         f"({type(err).__name__}: {err})") from None
    body = parse_json(data, f"{where}: the call", MAX_CALL)
    if not isinstance(body, dict) or not isinstance(body.get("roster"), dict):
        raise InputError(f"{where}={url}: not a Roundtable call (no roster)")
    return str(body.get("call")), body["roster"]


def check_owner(roster: Dict[str, str], name: Optional[str], key, where: str) -> None:
    """``name`` is at the table and ``key`` is the key that signed its package (one line)."""
    if name not in roster:
        raise InputError(f"{where}={name}: not in this call's roster "
                         f"({', '.join(sorted(roster)) or 'nobody'}: the table's signed "
                         "packages, by folder name)")
    if roster[name] != public_hex(key):
        raise InputError(f"{where}={name}: the key given is {public_hex(key)[:16]}..., but "
                         f"{name}'s package is signed by {roster[name][:16]}...: give the "
                         "export.signing_key that signed it")


class CodeSender:
    """``name``'s codes from ``runner`` (a ``LiveStream``: its estimate, not its render),
    signed into the call with the owner's ``key``. ``sent``: per packet (frame number) the
    source frame's time to sent, ms; ``dropped``: frames replaced before they were estimated."""

    def __init__(self, runner, name: str, key):
        self.runner, self.name, self.key = runner, name, key
        self.participant: Optional[Participant] = None
        self.sent: Dict[int, float] = {}
        self.dropped = 0
        self._mailbox = Mailbox()
        self._thread: Optional[threading.Thread] = None
        self._loop: Optional[asyncio.AbstractEventLoop] = None

    async def join(self, url: str, call: str, roster: Dict[str, str]) -> None:
        """Join ``call`` at ``url`` (``http://host:port/``, its ``?token=`` kept) on the
        running loop, which then carries the packets; starts the sender's thread."""
        import aiohttp

        base, query = split_url(url)
        self.participant = Participant(self.name, self.key, call, roster)
        async with aiohttp.ClientSession() as session:
            await self.participant.join(session, base, query)
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._run, name="roundtable-sender")
        self._thread.start()

    def offer(self, arrival: Arrival) -> None:
        """(source thread) A frame as it is due; ignored until joined."""
        if self._thread is not None and self._mailbox.put(arrival) is not None:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._mailbox.take()
            if item is None:
                return
            found = self.runner.estimate(item.frame)
            if found is not None:  # no face: nothing sent, receivers hold the last code
                head_to_camera, code, _ = found
                self._loop.call_soon_threadsafe(self._send, item.epoch_ms,
                                                pose_vector(head_to_camera), code.numpy())

    def _send(self, epoch_ms: float, pose, code) -> None:
        if self.participant.channel.readyState != "open":  # left the call meanwhile
            return
        frame = len(self.sent)
        self.participant.send(frame, epoch_ms, pose, code)
        self.sent[frame] = time.time() * 1e3 - epoch_ms

    async def close(self) -> None:
        """(on the loop) Stop the thread, then leave the call."""
        self._mailbox.close()
        if self._thread is not None:
            self._thread.join()
        if self.participant is not None:
            await self.participant.close()

