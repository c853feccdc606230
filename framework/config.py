"""The top-level config schema (``conf/config.yaml`` is composed onto it).

Component slots (``encoder``, ``deformer``, ``sampler``, ``field``, ``pose``, ``task``, ``data``)
are typed ``Any`` here: each option brings its own schema from the registry (see
``framework/registry.py``), which avoids Hydra's "X is not a subclass of Y" merge errors when a
slot switches between options. Sections that belong to a stage of the pipeline are typed here, so
``train.steps=abc`` fails at composition naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, List

from omegaconf import DictConfig


@dataclass
class RoundtableConfig:
    seed: int = 0
    #: ``cpu``, ``cuda``, ``cuda:1``... ; ``auto`` takes CUDA when present.
    device: str = "auto"
    #: metric keys a job returns to a sweeper (Optuna), e.g. ``[psnr_val, ms_per_frame]``.
    objectives: List[str] = field(default_factory=list)
    task: Any = None
    data: Any = None
    encoder: Any = None
    deformer: Any = None
    sampler: Any = None
    field: Any = None
    pose: Any = None


def register_schema() -> None:
    """Store the top-level schema as ``roundtable_schema`` (first in ``config.yaml``'s defaults)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="roundtable_schema", node=RoundtableConfig)


def device_of(cfg: DictConfig) -> str:
    import torch

    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return str(cfg.device)
