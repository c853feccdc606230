"""Headless Chromium from Debian's packages, driven by Playwright, for the browser tests and
bench/serve_latency.py. Nothing is downloaded: Playwright is pointed at the system browser.

``browser()`` skips the calling test with the reason when Playwright or the browser is missing
or cannot start (CI installs ``chromium`` in .ci/run). ``ServeProcess`` runs ``task=serve`` as
a user would; ``page_until`` waits on the page's state (``window.roundtable``).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterator

from tests.conftest import REPO

#: where Debian puts it; ROUNDTABLE_CHROMIUM overrides
CHROMIUM = os.environ.get("ROUNDTABLE_CHROMIUM", "/usr/bin/chromium")
#: headless on a closed network (docs: env/machines/python.md) and WebRTC on loopback only:
#: loopback candidates allowed, local addresses not hidden behind mDNS names
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--allow-loopback-in-peer-connection",
         "--disable-features=WebRtcHideLocalIpsWithMdns"]


def write_y4m(images, path: Path, fps: int = 30) -> Path:
    """RGB frames ``[H, W, 3]`` uint8 as a YUV4MPEG2 4:2:0 clip (Chromium's fake camera)."""
    import cv2

    h, w = images[0].shape[:2]
    with open(path, "wb") as out:
        out.write(f"YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
        for image in images:
            out.write(b"FRAME\n" + cv2.cvtColor(image, cv2.COLOR_RGB2YUV_I420).tobytes())
    return path


class BrowserUnavailable(RuntimeError):
    """Playwright or Chromium is missing or does not start; the message says which."""


@contextlib.contextmanager
def chromium(viewport=(1000, 640), camera: "Path | None" = None) -> Iterator[object]:
    """A fresh headless Chromium context (its own empty profile), closed afterwards; with
    ``camera`` (a ``.y4m`` clip, :func:`write_y4m`) its fake camera plays that clip, allowed
    without asking."""
    with chromiums([camera], viewport) as contexts:
        yield contexts[0]


@contextlib.contextmanager
def chromiums(cameras, viewport=(1000, 640)) -> Iterator[list]:
    """One Chromium per entry of ``cameras`` (a ``.y4m`` clip or None), each its own process
    and profile -- a fake camera is per browser -- driven by one Playwright."""
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError:
        raise BrowserUnavailable("playwright is not installed (pip install -e '.[dev]')") \
            from None
    if not Path(CHROMIUM).exists() and not shutil.which(CHROMIUM):
        raise BrowserUnavailable(f"{CHROMIUM} not found: apt-get install chromium "
                                 "(.ci/run does it)")
    profiles = [tempfile.mkdtemp(prefix="roundtable-chromium-") for _ in cameras]
    try:
        with sync_playwright() as pw, contextlib.ExitStack() as stack:
            contexts = []
            for profile, camera in zip(profiles, cameras):
                try:
                    context = pw.chromium.launch_persistent_context(
                        profile, executable_path=CHROMIUM, headless=True, args=FLAGS + ([
                            "--use-fake-device-for-media-stream",
                            "--use-fake-ui-for-media-stream",
                            f"--use-file-for-fake-video-capture={camera}"] if camera else []),
                        viewport={"width": viewport[0], "height": viewport[1]})
                except Error as err:
                    raise BrowserUnavailable(f"{CHROMIUM} did not start: "
                                             f"{str(err).splitlines()[0]}") from None
                stack.callback(context.close)
                contexts.append(context)
            yield contexts
    finally:
        for profile in profiles:
            shutil.rmtree(profile, ignore_errors=True)


@contextlib.contextmanager
def browser(viewport=(1000, 640), camera: "Path | None" = None) -> Iterator[object]:
    """``chromium()`` for a test: skips it, saying why, when no browser can be had."""
    with browsers([camera], viewport) as contexts:
        yield contexts[0]


@contextlib.contextmanager
def browsers(cameras, viewport=(1000, 640)) -> Iterator[list]:
    """``chromiums()`` for a test: skips it, saying why, when no browser can be had."""
    import pytest

    with contextlib.ExitStack() as stack:
        try:
            contexts = stack.enter_context(chromiums(cameras, viewport))
        except BrowserUnavailable as err:
            pytest.skip(f"no headless browser: {err}")
        yield contexts


# ------------------------------------------------------------------ task=serve in a browser

class ServeProcess:
    """``python -m framework.run task=serve serve.port=0 ...`` in a subprocess, its output
    kept in ``lines``; ``run_dir`` gets its metrics.json and stream_frames.json."""

    def __init__(self, overrides, run_dir):
        self.run_dir = run_dir
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "framework.run", "task=serve", "serve.port=0",
             f"hydra.run.dir={run_dir}", *overrides], cwd=REPO, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True)
        self.lines, self._url = [], threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            if re.search(r"^serve: http://", line):
                self._url.set()
        self._url.set()

    def url(self, timeout=180.0) -> str:
        self._url.wait(timeout)
        for line in self.lines:
            if line.startswith("serve: http://"):
                return line.split()[1]
        raise TimeoutError("task=serve printed no URL:\n" + "\n".join(self.lines[-30:]))

    def interrupt(self, timeout=60.0) -> int:
        """Ctrl-C; the exit code (TimeoutError if it does not exit in time)."""
        self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise TimeoutError("task=serve did not stop on SIGINT:\n"
                               + "\n".join(self.lines[-30:])) from None

    def close(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def page_until(page, expression, what, timeout=120.0):
    """Poll a JS expression on the page until it is truthy; returns its value."""
    deadline = time.monotonic() + timeout
    while True:
        value = page.evaluate(expression)
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}; the page's error: "
                               f"{page.evaluate('() => window.roundtable.error')}")
        time.sleep(0.2)


#: the page's frames decoded so far, from getStats() (inbound video, every track)
DECODED = """async () => {
  let n = 0;
  (await window.roundtable.pc.getStats()).forEach(s => {
    if (s.type === "inbound-rtp" && s.kind === "video") n += s.framesDecoded || 0; });
  return n; }"""
