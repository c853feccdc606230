"""Whose avatar this is: a web package signed by its owner's Ed25519 key, with a consent record.

Why (the thesis, section 5: impersonation): a receiver renders whatever package and codes it is
handed, so a package must say who agreed to be rendered, from which clip, and prove it. The
consent record ``{who, when, source_sha256, public_key}`` sits in the manifest, which also holds
the SHA-256 of every array, and ``manifest.sig`` is the owner's Ed25519 signature of the
manifest's exact bytes: one signature covers the record and every byte of the avatar.

Verification (:func:`verify_package`) refuses an unsigned package, a signature that does not
verify with the record's key, and -- where the call's roster names the participant's key --
a package signed by any other key, each in one line. Per-call packet keys are bound to the same
identity in framework/inference/web/packets.py.
"""

from __future__ import annotations

import hashlib
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import (Ed25519PrivateKey,
                                                               Ed25519PublicKey)

from framework.core.errors import InputError
from framework.core.io import atomic_path
from framework.core.jsonread import read_bytes
from framework.inference.web.package import MANIFEST, SIGNATURE, WebPackage, read_package

#: the largest key file read (a PEM Ed25519 key is 119 bytes)
_KEY_MAX = 4096


def public_hex(key: "Ed25519PrivateKey | Ed25519PublicKey") -> str:
    """The raw 32-byte public key, hex: how a record and a roster name an identity."""
    public = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    return public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw).hex()


def load_or_create_key(path: "str | Path") -> Tuple[Ed25519PrivateKey, bool]:
    """The Ed25519 key in ``path`` (PEM, PKCS#8), made there (mode 0600) when absent; and
    whether it was made."""
    path = Path(path)
    if not path.exists():
        key = Ed25519PrivateKey.generate()
        with atomic_path(path) as tmp:
            tmp.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                              serialization.PrivateFormat.PKCS8,
                                              serialization.NoEncryption()))
            os.chmod(tmp, 0o600)
        return key, True
    return load_key(path), False


def load_key(path: "str | Path") -> Ed25519PrivateKey:
    """The Ed25519 key in ``path`` (PEM, PKCS#8), or one line saying why not."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"signing key {path} not found (task=export export.format=web "
                         "export.signing_key=... makes one)")
    try:
        key = serialization.load_pem_private_key(read_bytes(path, "signing key", _KEY_MAX), None)
    except ValueError:
        raise InputError(f"signing key {path} is not a PEM private key") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise InputError(f"signing key {path} is not an Ed25519 key")
    return key


def file_sha256(path: "str | Path") -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def consent_record(key: Ed25519PrivateKey, who: str, source_clip: "str | Path | None",
                   when: Optional[datetime] = None,
                   source_sha256: Optional[str] = None) -> Dict[str, str]:
    """Who agreed to be rendered, when, from which clip (its SHA-256), under which key.
    ``source_sha256`` instead of the clip: a package re-signed keeps its record's clip."""
    if not who or len(who) > 200 or any(ch in who for ch in "\n\r"):
        raise InputError("consent: the owner's name must be one line of 1-200 characters")
    if source_sha256 is None and (source_clip is None or not Path(source_clip).is_file()):
        raise InputError(f"consent: the source clip {source_clip} is not a file")
    when = when or datetime.now(timezone.utc)
    return {"who": who, "when": when.isoformat(timespec="seconds"),
            "source_sha256": source_sha256 or file_sha256(source_clip),
            "public_key": public_hex(key)}


def owner_signature(key_path: "str | Path", who: str, source_clip: "str | Path"
                    ) -> Tuple[Dict[str, str], Any, bool]:
    """What ``export_web`` signs with: the consent record, the signing function, and whether
    the key was made now."""
    key, made = load_or_create_key(key_path)
    return consent_record(key, who, source_clip), key.sign, made


def verify_package(folder: "str | Path", expected_key: Optional[str] = None
                   ) -> Tuple[WebPackage, Dict[str, Any]]:
    """The package and its consent record, or one :class:`InputError` saying why not
    (module docstring); ``expected_key``: the participant's public key (hex) from the roster."""
    folder = Path(folder)
    package = read_package(folder)
    where = f"web package {folder}"
    record = package.manifest.get("consent")
    if not isinstance(record, dict) or not isinstance(record.get("public_key"), str):
        raise InputError(f"{where} carries no consent record: refused (unsigned)")
    if not (folder / SIGNATURE).is_file():
        raise InputError(f"{where} has no {SIGNATURE}: refused (unsigned)")
    try:
        public = Ed25519PublicKey.from_public_bytes(bytes.fromhex(record["public_key"]))
    except ValueError:
        raise InputError(f"{where}: the consent record's public key is malformed") from None
    signature = read_bytes(folder / SIGNATURE, f"{where}: signature", 64)
    try:
        public.verify(signature, read_bytes(folder / MANIFEST, f"{where}: manifest", 2 ** 20))
    except InvalidSignature:
        raise InputError(f"{where}: the signature does not verify with the key of "
                         f"{record.get('who')!r} (forged or altered)") from None
    if expected_key is not None and record["public_key"] != expected_key:
        raise InputError(f"{where} is signed by key {record['public_key'][:16]}..., not by "
                         f"the participant's key {expected_key[:16]}...: refused")
    return package, record
