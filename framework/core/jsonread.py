"""The one reader of JSON from outside: files users hand us and request bodies.

Why: ``json.loads`` recurses once per nesting level, so ``[[[[...`` a few thousand deep is a
``RecursionError``; it reads a file of any size whole; and a file that is not UTF-8 is a
``UnicodeDecodeError``. Every JSON input (dataset.json, export.json, metrics.json, camera paths,
expression files, the server's ``/offer`` body) goes through :func:`parse_json`, which bounds the
size and the nesting depth before parsing and turns every failure into one
:class:`~framework.core.errors.InputError` naming the input.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from framework.core.errors import InputError

#: deeper nesting than any Roundtable format has (dataset.json: 5 levels), far below recursion
MAX_DEPTH = 64
#: the default size bound of a JSON input
MAX_BYTES = 64 * 2 ** 20


def read_bytes(path: "str | Path", what: str, max_bytes: int = MAX_BYTES) -> bytes:
    """A file's bytes, refused (naming ``what``) when it is not a regular file or larger than
    ``max_bytes``; never more than ``max_bytes + 1`` bytes are read."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} {path} does not exist or is not a file")
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1)
    except OSError as err:
        raise InputError(f"{what} {path} cannot be read: {err.strerror}") from None
    if len(data) > max_bytes:
        raise InputError(f"{what} {path} is larger than {max_bytes // 2 ** 20} MiB")
    return data


def parse_json(data: bytes, what: str, max_bytes: int = MAX_BYTES) -> Any:
    """``data`` (UTF-8 JSON text) parsed, or one :class:`InputError` naming ``what``."""
    if len(data) > max_bytes:
        raise InputError(f"{what} is larger than {max_bytes // 2 ** 20} MiB")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise InputError(f"{what} is not UTF-8 text (byte {err.start})") from None
    depth = nesting_depth(data)
    if depth > MAX_DEPTH:
        raise InputError(f"{what} nests {depth} levels deep; at most {MAX_DEPTH} are read")
    try:
        return json.loads(text)
    except (json.JSONDecodeError, RecursionError) as err:
        raise InputError(f"{what} is not valid JSON ({err})") from None
    except MemoryError:
        raise InputError(f"{what} ({len(data) / 2 ** 20:.0f} MiB) is more JSON than the memory "
                         "available to this process can parse") from None


def read_json(path: "str | Path", what: str, max_bytes: int = MAX_BYTES) -> Any:
    """:func:`read_bytes` then :func:`parse_json`; errors name ``what`` and the file."""
    return parse_json(read_bytes(path, what, max_bytes), f"{what} {path}", max_bytes)


def nesting_depth(data: bytes, chunk: int = 2 ** 18) -> int:
    """The deepest bracket nesting of JSON text, strings left out. Vectorised a ``chunk`` at a
    time, what is open (the depth, a string, a run of backslashes) carried from one to the
    next, so it needs a few MiB whatever the size (issue 32: with the strings cut out by a
    regex and the whole text scanned at once it took 22 bytes per byte, a traceback for a
    626 MB dataset.json under ``ulimit -v``)."""
    depth = deepest = 0
    inside, slashes = 0, 0  # within a string at the chunk's start; backslashes ending it
    for at in range(0, len(data), chunk):
        codes = np.frombuffer(data, np.uint8, count=min(chunk, len(data) - at), offset=at)
        index = np.arange(len(codes), dtype=np.int32)
        slash = codes == ord("\\")
        last_other = np.maximum.accumulate(np.where(slash, -1, index))
        run = index - last_other + np.where(last_other < 0, slashes, 0)  # backslashes up to i
        escaped = np.concatenate(([slashes], run[:-1])) % 2 == 1
        quotes = np.cumsum((codes == ord('"')) & ~escaped, dtype=np.int32) + inside
        outside = quotes % 2 == 0
        steps = (outside & ((codes == ord("[")) | (codes == ord("{")))).astype(np.int32)
        steps -= outside & ((codes == ord("]")) | (codes == ord("}")))
        levels = np.cumsum(steps, dtype=np.int64)
        deepest = max(deepest, depth + int(levels.max()))
        depth += int(levels[-1])
        inside, slashes = int(quotes[-1] % 2), int(run[-1])
    return deepest
