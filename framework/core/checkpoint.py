"""Checkpoints: a trained avatar, self-contained and safe to load from an untrusted file.

A checkpoint holds the model-defining config (by registry names), the weights (occupancy grid
and deformation nodes included, as buffers), the optimiser state, the step, RNG states (so a
resumed run continues exactly), the scene box, and the dataset's expression normalisation and
face model (so the live path needs nothing else). It is written with ``torch.save`` to a temp
file and renamed, and read with ``torch.load(weights_only=True)``: only tensors and plain
containers, never arbitrary pickled objects.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict

import torch
from omegaconf import DictConfig, OmegaConf

from framework.core.errors import InputError
from framework.core.io import atomic_path

FORMAT = "roundtable-checkpoint"
VERSION = 1
#: The config slots that define the model; a checkpoint is only valid for these.
MODEL_SLOTS = ("encoder", "deformer", "field", "sampler")


def model_config(cfg: DictConfig) -> Dict[str, Any]:
    return {slot: OmegaConf.to_container(cfg[slot], resolve=True) for slot in MODEL_SLOTS}


def save(path: "str | Path", payload: Dict[str, Any]) -> None:
    payload = {"format": FORMAT, "version": VERSION, **payload}
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load(path: "str | Path") -> Dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint {path} does not exist; train one with task=train "
                         "(or point train.checkpoint / checkpoint= at an existing file)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise InputError(f"checkpoint {path} cannot be read ({type(err).__name__}: {err}); "
                         "it is damaged or not a Roundtable checkpoint") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise InputError(f"{path} is not a Roundtable checkpoint")
    if payload.get("version") != VERSION:
        raise InputError(f"checkpoint {path} has format version {payload.get('version')}; "
                         f"this Roundtable reads version {VERSION}")
    return payload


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
