"""The web package's manifest language: the format's name and version, the per-file entry
(dtype, shape, size, SHA-256), and typed field rules that check every manifest value a reader
uses before it is used (issue 32: ``occupancy.res: "x"`` was a TypeError deep in a reader).

The two kinds of package (framework/inference/web/baked_package.py, splat_package.py) declare
their sections with these rules; framework/inference/web/package.py reads and writes both.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, Optional

import numpy as np
import torch

from framework.core.errors import InputError

FORMAT = "roundtable-web-avatar"
#: 2: a ``kind`` (``baked`` or ``splats``) and the deformer as an ONNX graph (version 1 carried
#: dq_grid's arrays for a hand-written copy in the page)
VERSION = 2
MANIFEST = "manifest.json"
#: the owner's signature of the manifest's bytes (framework/inference/web/provenance.py)
SIGNATURE = "manifest.sig"


@dataclass(frozen=True)
class Rule:
    """One manifest value's rule: a test and what it expects, in words."""

    test: Callable[[Any], bool]
    what: str


class Maybe(dict):
    """A section that may be null (a rigid avatar has no deformer)."""


def is_int(value: Any, lo: int = 0, hi: int = 2 ** 31) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi


def count(lo: int = 0, hi: int = 2 ** 31) -> Rule:
    return Rule(lambda v: is_int(v, lo, hi), f"an integer in [{lo}, {hi}]")


def finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and \
        math.isfinite(value)


def vector(n: Optional[int] = None) -> Rule:
    return Rule(lambda v: isinstance(v, list) and (n is None or len(v) == n) and
                all(finite(x) for x in v), f"a list of {n or 'finite'} numbers")


def one_of(*names: str) -> Rule:
    return Rule(lambda v: v in names, "one of " + ", ".join(names))


NUMBER = Rule(finite, "a finite number")
TEXT = Rule(lambda v: isinstance(v, str), "a string")


def check_fields(value: Any, rule: Any, name: str, where: str) -> None:
    """``value`` against ``rule`` (a :class:`Rule`, or a section of them), before any use."""
    if isinstance(rule, Rule):
        if not rule.test(value):
            raise InputError(f"{where}: manifest field {name} is {shown(value)}; expected "
                             f"{rule.what}")
        return
    if value is None and isinstance(rule, Maybe):
        return
    if not isinstance(value, dict):
        raise InputError(f"{where}: manifest field {name} is {shown(value)}; expected an "
                         f"object{' or null' if isinstance(rule, Maybe) else ''}")
    for key, inner in rule.items():
        if key not in value:
            raise InputError(f"{where}: the manifest lacks {name}.{key}")
        check_fields(value[key], inner, f"{name}.{key}", where)


def check_sections(manifest: Dict[str, Any], schema: Dict[str, Any], where: str) -> None:
    """Every section of ``schema`` present in ``manifest`` and checked."""
    for key, rule in schema.items():
        if key not in manifest:
            raise InputError(f"{where}: the manifest lacks {key}")
        check_fields(manifest[key], rule, key, where)


def check_shapes(arrays: Dict[str, np.ndarray], needs: Dict[str, list], where: str) -> None:
    """Each array of ``needs`` present with exactly its shape (a reader indexes by them)."""
    for name, shape in needs.items():
        if name not in arrays or list(arrays[name].shape) != shape:
            raise InputError(f"{where}: {name} must have shape {shape}, has "
                             f"{list(arrays[name].shape) if name in arrays else 'no file'}")


def shown(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else \
        str(value)
    return f"{type(value).__name__} {text[:40]}{'...' if len(text) > 40 else ''}"


def little_endian(array: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False)


def entry(array: np.ndarray) -> Dict[str, Any]:
    """A file's manifest entry: what a reader checks before using a byte of it."""
    data = little_endian(array)
    return {"dtype": str(array.dtype), "shape": list(array.shape), "bytes": data.nbytes,
            "sha256": hashlib.sha256(data.tobytes()).hexdigest()}


def floats(value) -> list:
    return [float(v) for v in np.asarray(torch.as_tensor(value).detach().cpu()).ravel()]


def bits(mask: torch.Tensor) -> np.ndarray:
    """A bool mask as one bit per element, little-endian bit order (the page's ``cellBit``)."""
    return np.packbits(mask.numpy().astype(bool), bitorder="little")
