"""The MediaPipe models shipped with Roundtable (Apache-2.0: ``README.md`` and ``LICENSE`` here).

Why shipped: an installed package must run ``data=video`` without files beside a checkout. Why
verified on every load: package data can be damaged (a partial copy, a bad disk) or replaced,
and a wrong model would fail deep inside LiteRT or, worse, run and give wrong landmarks. The
manifest is ``SHA256SUMS``. Models are handed out as bytes (LiteRT takes ``model_content``), so
the bytes that were verified are the bytes that run, and a zipped install works too.
"""

from __future__ import annotations

import hashlib
from importlib import resources
from pathlib import Path
from typing import Dict, Tuple

from framework.core.errors import InputError

FACE_LANDMARKER = "face_landmarker.task"
SELFIE_SEGMENTATION = "selfie_segmentation.tflite"
MANIFEST = "SHA256SUMS"
#: a MediaPipe model is a few MB; a user's path to something far larger is a mistake, and
#: reading it whole would exhaust memory first.
MAX_MODEL_BYTES = 256 * 2 ** 20


def manifest() -> Dict[str, str]:
    """``{file name: sha256 hex}`` as listed in ``SHA256SUMS``."""
    digests = {}
    for line in (resources.files(__name__) / MANIFEST).read_text().splitlines():
        if line.strip():
            digest, name = line.split(maxsplit=1)
            digests[name.lstrip("*")] = digest.lower()
    return digests


def packaged_model(name: str) -> Tuple[str, bytes]:
    """``(location, content)`` of the packaged model ``name``, its SHA-256 checked."""
    expected = manifest().get(name)
    if expected is None:
        raise InputError(f"no packaged model {name!r}; packaged: {', '.join(sorted(manifest()))}")
    entry = resources.files(__name__) / name
    try:
        content = entry.read_bytes()
    except OSError as err:
        raise InputError(f"packaged model {entry} cannot be read ({err.strerror or err}); "
                         "reinstall roundtable") from None
    actual = hashlib.sha256(content).hexdigest()
    if actual != expected:
        raise InputError(f"packaged model {entry} is damaged or replaced: sha256 {actual}, "
                         f"expected {expected} (SHA256SUMS); reinstall roundtable")
    return str(entry), content


def model_content(path: "str | Path | None", name: str, what: str,
                  hint: str) -> Tuple[str, bytes]:
    """``(location, content)``: the packaged ``name`` when ``path`` is None or empty, else the
    user's file, which must exist (it is not compared with the packaged digest)."""
    if path is None or str(path).strip() == "":
        return packaged_model(name)
    file = Path(path).expanduser()
    if not file.is_file():
        raise InputError(f"{what} {file} does not exist ({hint}; leave it unset for the "
                         "packaged model)")
    size = file.stat().st_size
    if size > MAX_MODEL_BYTES:
        raise InputError(f"{what} {file} is {size / 2 ** 20:.0f} MiB; a MediaPipe model is a "
                         f"few MiB (at most {MAX_MODEL_BYTES // 2 ** 20} MiB accepted)")
    return str(file), file.read_bytes()

