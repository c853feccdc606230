"""Headless Chromium from Debian's packages, driven by Playwright, for the browser tests and
bench/serve_latency.py. Nothing is downloaded: Playwright is pointed at the system browser.

``browser()`` skips the calling test with the reason when Playwright or the browser is missing
or cannot start (CI installs ``chromium`` in .ci/run).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterator

#: where Debian puts it; ROUNDTABLE_CHROMIUM overrides
CHROMIUM = os.environ.get("ROUNDTABLE_CHROMIUM", "/usr/bin/chromium")
#: headless on a closed network (docs: env/machines/python.md) and WebRTC on loopback only:
#: loopback candidates allowed, local addresses not hidden behind mDNS names
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--allow-loopback-in-peer-connection",
         "--disable-features=WebRtcHideLocalIpsWithMdns"]


class BrowserUnavailable(RuntimeError):
    """Playwright or Chromium is missing or does not start; the message says which."""


@contextlib.contextmanager
def chromium(viewport=(1000, 640)) -> Iterator[object]:
    """A fresh headless Chromium context (its own empty profile), closed afterwards."""
    try:
        from playwright.sync_api import Error, sync_playwright
    except ImportError:
        raise BrowserUnavailable("playwright is not installed (pip install -e '.[dev]')") \
            from None
    if not Path(CHROMIUM).exists() and not shutil.which(CHROMIUM):
        raise BrowserUnavailable(f"{CHROMIUM} not found: apt-get install chromium "
                                 "(.ci/run does it)")
    profile = tempfile.mkdtemp(prefix="roundtable-chromium-")
    try:
        with sync_playwright() as pw:
            try:
                context = pw.chromium.launch_persistent_context(
                    profile, executable_path=CHROMIUM, args=FLAGS, headless=True,
                    viewport={"width": viewport[0], "height": viewport[1]})
            except Error as err:
                raise BrowserUnavailable(f"{CHROMIUM} did not start: "
                                         f"{str(err).splitlines()[0]}") from None
            try:
                yield context
            finally:
                context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


@contextlib.contextmanager
def browser(viewport=(1000, 640)) -> Iterator[object]:
    """``chromium()`` for a test: skips it, saying why, when no browser can be had."""
    import pytest

    with contextlib.ExitStack() as stack:
        try:
            context = stack.enter_context(chromium(viewport))
        except BrowserUnavailable as err:
            pytest.skip(f"no headless browser: {err}")
        yield context
