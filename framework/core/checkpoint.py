"""Checkpoints: a trained avatar, self-contained and safe to load from an untrusted file.

A checkpoint holds the model-defining config (by registry names), the weights (occupancy grid
and deformation nodes included, as buffers), the optimiser state, the step, RNG states (so a
resumed run continues exactly), the scene box, and the dataset's expression normalisation and
face model (so the live path needs nothing else). It is written with ``torch.save`` to a temp
file and renamed, and read with ``torch.load(weights_only=True)``: only tensors and plain
containers, never arbitrary pickled objects.

``torch.load`` checks no checksum, so damage inside the weights would load silently: the payload
carries a SHA-256 digest of everything in it (keys, values, tensor dtypes, shapes and bytes),
computed at save and verified at load, and the model's weights must be finite. Every error
names the file.

Sizes are checked before anything is read: a torch checkpoint is a zip file, whose central
directory states every record's uncompressed size, so a small file that inflates to gigabytes
(Roundtable never compresses its records) or a checkpoint that memory cannot hold is refused
before ``torch.load``; after it, no tensor may claim more elements than its storage holds (a
stride-0 view would otherwise be materialised by the digest).
"""

from __future__ import annotations

import hashlib
import pickle
import shutil
import warnings
import zipfile
from pathlib import Path
from typing import Any, Dict

import torch
from omegaconf import DictConfig, OmegaConf

from framework.core.errors import InputError
from framework.core.io import atomic_path, no_space
from framework.core.memory import available_memory_bytes, gib

FORMAT = "roundtable-checkpoint"
#: 2: the payload carries a digest (version 1 had none).
VERSION = 2
#: The config slots that define the model; a checkpoint is only valid for these.
MODEL_SLOTS = ("encoder", "deformer", "field", "sampler")


def model_config(cfg: DictConfig) -> Dict[str, Any]:
    return {slot: OmegaConf.to_container(cfg[slot], resolve=True) for slot in MODEL_SLOTS}


def digest(payload: Dict[str, Any]) -> str:
    """SHA-256 over a payload's keys and values (its own ``digest`` entry left out)."""
    h = hashlib.sha256()
    _hash(h, {k: v for k, v in payload.items() if k != "digest"})
    return h.hexdigest()


def _hash(h: "hashlib._Hash", value: Any) -> None:
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous().reshape(-1)
        h.update(f"tensor:{t.dtype}:{list(value.shape)}:".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, dict):
        h.update(f"dict:{len(value)}:".encode())
        for key in sorted(value, key=repr):
            _hash(h, key)
            _hash(h, value[key])
    elif isinstance(value, (list, tuple)):
        h.update(f"{type(value).__name__}:{len(value)}:".encode())
        for item in value:
            _hash(h, item)
    else:
        h.update(f"{type(value).__name__}:{value!r};".encode())


def save(path: "str | Path", payload: Dict[str, Any]) -> None:
    path = Path(path)
    payload = {"format": FORMAT, "version": VERSION, **payload}
    payload["digest"] = digest(payload)
    try:
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)
    except RuntimeError:  # torch's writer reports a full disk as "basic_ios::clear"
        if shutil.disk_usage(path.parent).free < size_of(payload):
            raise no_space(path) from None
        raise


def size_of(payload: Any) -> int:
    """The bytes of a payload's tensors: about the size of its checkpoint file."""
    return sum(t.numel() * t.element_size() for _, t in _tensors(payload, ""))


def load(path: "str | Path") -> Dict[str, Any]:
    """A verified checkpoint payload, or an :class:`InputError` naming ``path`` and the cause."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"checkpoint {path} is a folder, not a checkpoint file" + (
            f" (it holds {path / 'checkpoint.pt'}: give that)"
            if (path / "checkpoint.pt").is_file() else ""))
    if not path.is_file():
        raise InputError(f"checkpoint {path} does not exist; train one with task=train "
                         "(or point train.checkpoint / checkpoint= at an existing file)")
    _check_declared_sizes(path)
    try:
        with warnings.catch_warnings():  # e.g. "pickle protocol 4": the error below says it all
            warnings.simplefilter("ignore")
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # not PyTorch's advice (retry with weights_only=False): that would run the file's code
        raise InputError(f"{path} is not a Roundtable checkpoint: it is damaged or holds "
                         "pickled Python objects, which Roundtable never loads") from None
    except Exception as err:
        reason = str(err).strip().split(". ")[0].splitlines()[0] if str(err).strip() else ""
        raise InputError(f"checkpoint {path} cannot be read ({type(err).__name__}: "
                         f"{reason[:160]}); it is damaged or not a Roundtable checkpoint") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"{path} is not a Roundtable checkpoint")
    if payload.get("version") != VERSION:
        raise InputError(f"checkpoint {path} has format version {payload.get('version')!r}; "
                         f"this Roundtable reads version {VERSION} (train it again)")
    _check_views(path, payload)
    if payload.get("digest") != digest(payload):
        raise InputError(f"checkpoint {path} is damaged: its contents do not match the digest "
                         "stored when it was written")
    _check_fields(path, payload)
    bad = [k for k, v in _tensors(payload, "payload")
           if v.is_floating_point() and not v.isfinite().all()]
    if bad:  # any tensor: the model's weights, the refiner's, the face model, Adam's moments
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise InputError(f"checkpoint {path} holds NaN/inf values ({', '.join(bad[:3])}{more})"
                         "; it cannot be rendered or resumed")
    return payload



def _check_fields(path: Path, payload: Dict[str, Any]) -> None:
    """Every field a reader uses, of the right type and shape: a file damaged and given a fresh,
    valid digest is one line naming the field, not a traceback from the code that uses it."""
    def need(key: str, ok: bool, expected: str) -> None:
        if not ok:
            value = payload.get(key)
            found = "missing" if key not in payload else \
                (f"a tensor {list(value.shape)} of {value.dtype}"
                 if isinstance(value, torch.Tensor) else f"{type(value).__name__} "
                 f"{str(value)[:40]!r}")
            raise InputError(f"checkpoint {path} is damaged: {key} is {found}, expected "
                             f"{expected}")

    def count(key: str) -> bool:
        value = payload.get(key)
        return isinstance(value, int) and not isinstance(value, bool) and value >= 0

    def vector(key: str, size: int) -> bool:
        value = payload.get(key)
        return isinstance(value, torch.Tensor) and value.is_floating_point() and \
            tuple(value.shape) == (size,) and bool(value.isfinite().all())

    def tensors(key: str) -> bool:
        value = payload.get(key)
        return isinstance(value, dict) and all(isinstance(k, str) and isinstance(v, torch.Tensor)
                                               for k, v in value.items())

    need("step", count("step"), "a step count")
    need("code_dim", count("code_dim"), "a code size")
    need("model", tensors("model"), "a state dict (names -> tensors)")
    config = payload.get("model_config")
    need("model_config", isinstance(config, dict) and
         all(isinstance(config.get(slot), dict) for slot in MODEL_SLOTS),
         f"a mapping with the sections {', '.join(MODEL_SLOTS)}")
    need("aabb", vector("aabb", 6) and bool((payload["aabb"][3:] > payload["aabb"][:3]).all()),
         "6 finite numbers, max above min on every axis")
    code_dim = payload["code_dim"]
    need("expression_mean", vector("expression_mean", code_dim), f"{code_dim} finite numbers")
    need("expression_std", vector("expression_std", code_dim) and
         bool((payload["expression_std"] > 0).all()), f"{code_dim} finite numbers above 0")
    need("background", vector("background", 3), "3 finite numbers (an RGB colour)")
    need("face_model", "face_model" not in payload or tensors("face_model"),
         "a mapping of names to tensors")
    for key in ("dataset", "dataset_digest"):
        need(key, isinstance(payload.get(key), (str, type(None))), "a path or null")
    refiner = payload.get("refiner_config")
    need("refiner_config", "refiner_config" not in payload or
         (isinstance(refiner, dict) and isinstance(refiner.get("name"), str)),
         "a mapping with the refiner's name")
    if refiner is not None:  # checked whatever the task, not only by those that build it
        from framework.core import registry
        from framework.core.discovery import load_plugins

        load_plugins()
        if refiner["name"] not in registry.names("refiner"):
            raise InputError(f"checkpoint {path}: refiner_config names refiner "
                             f"{refiner['name'][:40]!r}, which is not registered; choices: "
                             f"{', '.join(registry.names('refiner'))}")
    need("refiner", "refiner" not in payload or tensors("refiner"),
         "a state dict (names -> tensors)")
    for key in ("optimizer", "scheduler"):  # the resume state, absent from bakes
        need(key, key not in payload or isinstance(payload[key], dict), "a state dict")
    for key in ("rng_torch", "rng_batch"):
        value = payload.get(key)
        need(key, key not in payload or (isinstance(value, torch.Tensor) and
                                         value.dtype == torch.uint8 and value.dim() == 1),
             "an RNG state (a uint8 vector)")


def _check_declared_sizes(path: Path) -> None:
    """Refuse, before reading them, records larger than the file (compressed) or than memory:
    loading takes the records' size, and the digest one copy of the largest record on top."""
    try:
        with zipfile.ZipFile(path) as archive:
            sizes = [info.file_size for info in archive.infolist()]
    except Exception as err:  # whatever damaged bytes make zipfile raise
        raise InputError(f"checkpoint {path} cannot be read ({type(err).__name__}: "
                         f"{str(err)[:160]}): it is damaged or is not a Roundtable "
                         "checkpoint") from None
    declared, on_disk = sum(sizes), path.stat().st_size
    if declared > on_disk:
        raise InputError(f"checkpoint {path} is damaged: its records declare {gib(declared)} "
                         f"in a {gib(on_disk)} file (Roundtable writes them uncompressed)")
    needed = declared + max(sizes, default=0)
    available = available_memory_bytes()
    if available is not None and needed > available:
        raise InputError(f"checkpoint {path} needs {gib(needed)} of memory to load and "
                         f"verify; {gib(available)} is available")


def _check_views(path: Path, payload: Any) -> None:
    """No tensor may address more bytes than its storage holds (an expanded, stride-0 view)."""
    for where, t in _tensors(payload, "payload"):
        if t.numel() * t.element_size() > t.untyped_storage().nbytes():
            raise InputError(f"checkpoint {path} is damaged: {where} claims {list(t.shape)} "
                             f"elements over a storage of {t.untyped_storage().nbytes()} bytes")


def _tensors(value: Any, where: str):
    """``(where, tensor)`` for every tensor in nested dicts and lists."""
    if isinstance(value, torch.Tensor):
        yield where, value
    elif isinstance(value, dict):
        for key, item in value.items():
            yield from _tensors(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for i, item in enumerate(value):
            yield from _tensors(item, f"{where}[{i}]")


def load_state(path: "str | Path", module: Any, state: Any, what: str) -> None:
    """``module.load_state_dict(state)`` (a module, optimizer or scheduler), refused as one line
    naming the file, the field and the first mismatch (a key and both shapes), not torch's
    multi-line dump or a traceback from inside it."""
    if not isinstance(state, dict):
        raise InputError(f"checkpoint {path}: {what} is a {type(state).__name__}, not a state "
                         "dict")
    try:
        with warnings.catch_warnings():  # "copying into a meta parameter is a no-op": intended
            warnings.simplefilter("ignore")
            module.load_state_dict(state)
    except (RuntimeError, ValueError, TypeError, KeyError, IndexError, AttributeError) as err:
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        first = lines[1] if len(lines) > 1 and lines[0].startswith("Error(s) in loading") \
            else (lines or [type(err).__name__])[0]
        raise InputError(f"checkpoint {path}: {what} does not fit its model config: "
                         f"{first[:240]}") from None


def check_same_model(saved: Dict[str, Any], cfg: DictConfig, path: "str | Path") -> None:
    """Resuming (or loading weights) under another model config is an error naming the keys."""
    current = model_config(cfg)
    diffs = []
    for slot in MODEL_SLOTS:
        a, b = saved.get(slot), current.get(slot)
        if a != b:
            a_flat = _flatten(a, slot)
            b_flat = _flatten(b, slot)
            diffs += [k for k in sorted(set(a_flat) | set(b_flat)) if a_flat.get(k) != b_flat.get(k)]
    if diffs:
        raise InputError(f"checkpoint {path} was trained with another model config "
                         f"(differs in {', '.join(diffs[:6])}); use the same encoder/deformer/"
                         "field/sampler options or train a new one")


def _flatten(node: Any, prefix: str) -> Dict[str, Any]:
    if isinstance(node, dict):
        out: Dict[str, Any] = {}
        for k, v in node.items():
            out.update(_flatten(v, f"{prefix}.{k}"))
        return out
    return {prefix: node}
