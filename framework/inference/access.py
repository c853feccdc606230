"""Who may connect to ``task=view`` / ``task=serve``: loopback by default; elsewhere only with a
token that the server generates and prints in its URL."""

from __future__ import annotations

import hmac
import ipaddress
import secrets
from typing import Optional


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` only accepts connections from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def token_for(host: str) -> Optional[str]:
    """A fresh URL token when ``host`` is reachable from elsewhere; None on loopback."""
    return None if is_loopback(host) else secrets.token_urlsafe(18)


def token_ok(given: Optional[str], expected: Optional[str]) -> bool:
    """Constant-time check of a request's token (anything passes when none is expected)."""
    return expected is None or (given is not None and
                                hmac.compare_digest(given.encode(), expected.encode()))

