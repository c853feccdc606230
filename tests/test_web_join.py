"""The call as a user starts it: ``task=serve ... serve.me=alice`` sends the host's own codes,
``task=join`` from a second process sends bob's, and the page (headless Chromium) draws each
participant's avatar moving with the codes sent; the page says whom it waits for before they
join, and the server prints every URL a participant opens."""

from __future__ import annotations

import base64
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("aiortc", reason="the call needs the live extra: pip install '.[live]'")

from tests.browser import ServeProcess, browser, page_until  # noqa: E402
from tests.conftest import REPO  # noqa: E402
from tests.tiny_avatar import DATA  # noqa: E402
from tests.web_avatar import avatar_variants, signed_table, web_baked  # noqa: E402,F401


def _pem(key, path):
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    return path


def _canvas(page, seat: int) -> np.ndarray:
    data = page.evaluate(f"() => window.roundtable.seats[{seat}].shown()")
    return np.frombuffer(base64.b64decode(data), np.uint8).astype(float)


def _changed(page, seat: int, before: np.ndarray, timeout: float = 60.0) -> np.ndarray:
    """The seat's canvas once it differs from ``before`` (or the last one seen, at timeout)."""
    deadline = time.monotonic() + timeout
    while True:
        now = _canvas(page, seat)
        if np.abs(now - before).mean() > 0.5 or time.monotonic() > deadline:
            return now
        time.sleep(0.05)


def test_start_a_call_join_it_and_every_avatar_moves_with_its_codes(web_baked, tmp_path):  # noqa: F811
    # the packages drawn: the tiny bake made dense, its deformer moving with the code
    keys = signed_table(avatar_variants(web_baked)["deformed"], tmp_path / "table",
                        ["alice", "bob"])
    alice, bob = (_pem(keys[n], tmp_path / f"{n}.key") for n in ("alice", "bob"))
    served = ServeProcess(DATA + [f"avatar={web_baked}", "stream.size=32",
                                  f"serve.web_package={tmp_path / 'table'}", "serve.relay=true",
                                  "serve.me=alice", f"serve.key={alice}"], tmp_path / "serve")
    joined = None
    try:
        url = served.url(timeout=600)
        deadline = time.monotonic() + 60  # the lines after the URL's
        while not any("bob joins" in line for line in served.lines) and \
                time.monotonic() < deadline:
            time.sleep(0.1)
        lines = "\n".join(served.lines)
        assert f"serve: page of alice: {url}avatar?me=alice" in lines, lines
        assert f"serve: page of bob: {url}avatar?me=bob" in lines, lines
        assert f"serve: bob joins: python -m framework.run task=join join.url={url} " \
               "join.me=bob" in lines, lines
        assert "alice joins" not in lines  # the host sends alice's codes itself
        with browser() as context:
            page = context.new_page()
            page.goto(f"{url}avatar")  # a listener: both seats
            page_until(page, "() => window.roundtable.waiting && "
                             "window.roundtable.waiting.includes('bob to join')",
                       "the page waiting for bob", timeout=300)
            joined = subprocess.Popen(
                [sys.executable, "-m", "framework.run", "task=join", *DATA,
                 f"avatar={web_baked}", f"join.url={url}", "join.me=bob", f"join.key={bob}",
                 f"hydra.run.dir={tmp_path / 'join'}"], cwd=REPO, stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT, text=True)
            drawing = "() => window.roundtable.seats.every(s => s.frames >= 2)"
            page_until(page, drawing, "both avatars drawn", timeout=600)
            before = [_canvas(page, s) for s in (0, 1)]
            frames = page.evaluate("() => window.roundtable.seats.map(s => s.frames)")
            page_until(page, f"() => window.roundtable.seats.every((s, i) => s.frames >= "
                             f"{frames}[i] + 4)", "four more codes drawn at each seat",
                       timeout=300)
            # each seat's canvas until it differs from before: a clip looped at a period that
            # divides the draws between two snapshots shows the same frame again
            after = [_changed(page, s, before[s]) for s in (0, 1)]
            state = page.evaluate("() => ({waiting: window.roundtable.waiting, "
                                  "fps: window.roundtable.fps, lastMs: window.roundtable.lastMs,"
                                  " drawn: window.roundtable.seats.map(s => s.renderedFrame),"
                                  " error: window.roundtable.error, "
                                  "names: window.roundtable.seats.map(s => s.name)})")
        joined.send_signal(subprocess.signal.SIGINT)
        out, _ = joined.communicate(timeout=60)
        assert joined.returncode == 0, out
        assert served.interrupt() == 0
    finally:
        if joined is not None and joined.poll() is None:
            joined.kill()
        served.close()
    assert state["names"] == ["alice", "bob"] and state["error"] is None
    assert state["waiting"] is None and state["fps"] > 0 and state["lastMs"]["draw"] > 0
    for old, new in zip(before, after):  # each avatar moved: its codes (and pose) changed
        assert old.max() > 0 and np.abs(new - old).mean() > 0.5, (frames, state)
    assert "codes sent" in out and "join: sending bob's codes into call-" in out


def test_a_wrong_name_key_or_address_is_one_line():
    """What serve.me and task=join check before the avatar loads: the name is at the table,
    the key signed its package, the call answers."""
    import asyncio
    import socket

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from framework.core.errors import InputError
    from framework.inference.web.provenance import public_hex
    from framework.inference.web.sender import check_owner, fetch_call

    alice, mallory = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    roster = {"alice": public_hex(alice)}
    check_owner(roster, "alice", alice, "join.me")
    with pytest.raises(InputError, match=r"join.me=bob: not in this call's roster \(alice"):
        check_owner(roster, "bob", alice, "join.me")
    with pytest.raises(InputError, match="alice's package is signed by"):
        check_owner(roster, "alice", mallory, "join.me")
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(InputError, match="the call cannot be reached"):
        asyncio.run(fetch_call(f"http://127.0.0.1:{port}/", "join.url"))
