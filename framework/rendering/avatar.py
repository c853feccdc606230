"""A trained avatar loaded from a checkpoint: the graph plus its expression normalisation,
background and face model.

The graph is rebuilt from the checkpoint's own model config (registry names and options), so
no training config is needed, and a checkpoint keeps working when a class moves between
modules. It lives beside the graph because both training (``task=bake`` distils from a loaded
avatar) and inference load avatars.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, Mapping

import torch
from omegaconf import OmegaConf

from framework.core import checkpoint
from framework.core.config import NO_REFINER, InferenceConfig
from framework.core.errors import InputError
from framework.rendering.graph import AvatarGraph, planned_graph
from framework.rendering.renderer import Renderer

if TYPE_CHECKING:
    from framework.data.dataset import Dataset


@dataclass
class Avatar:
    graph: AvatarGraph
    expression_mean: torch.Tensor
    expression_std: torch.Tensor
    background: torch.Tensor
    face_model: Dict[str, torch.Tensor]
    #: how the checkpoint names its training dataset (``Dataset.reference``), untrusted
    dataset_reference: Dict[str, Any]
    step: int
    path: Path
    #: ``fit`` (face-model coefficients, from the live pose fit) or ``blendshapes``
    #: (MediaPipe's scores, from the live landmarker): what drives this avatar
    code_source: str = "fit"
    #: the refiner it was trained with (``NO_REFINER``: no per-frame corrections)
    refiner: str = NO_REFINER

    def training_dataset(self) -> "Dataset":
        """The dataset this avatar was trained on, if the checkpoint still finds it (relative to
        itself, with the same dataset.json), else an InputError saying why."""
        from framework.data.dataset import Dataset

        return Dataset.named_by(self.path, self.dataset_reference)

    def normalise(self, code: torch.Tensor) -> torch.Tensor:
        """Raw expression code(s) of the face model -> the network's normalised code."""
        return (code.to(self.expression_mean) - self.expression_mean) / self.expression_std

    @property
    def device(self) -> torch.device:
        return self.graph.aabb.device

    def renderer(self, options: InferenceConfig) -> Renderer:
        """The one view renderer (framework/rendering/renderer.py) with ``options``."""
        return Renderer(self.graph, self.background, options)


def load_avatar(path: "str | Path", device: str = "cpu") -> Avatar:
    """The avatar saved at ``path`` (checked: format, model config against the weights)."""
    return avatar_from(checkpoint.load(path), path, device)


def avatar_from(saved: Mapping[str, Any], path: "str | Path", device: str = "cpu") -> Avatar:
    """The avatar of an already loaded checkpoint ``saved`` (read from ``path``): for a caller
    that also needs the checkpoint's other entries, without reading the file twice."""
    from framework.core.discovery import load_plugins

    load_plugins()
    cfg = OmegaConf.create(saved["model_config"])
    # the state is checked against the graph its config plans before that graph is allocated
    planned = planned_graph(cfg, saved["aabb"], int(saved["code_dim"]))
    if planned is not None:
        checkpoint.load_state(path, planned, saved["model"], "model")
    graph = AvatarGraph(cfg, saved["aabb"], int(saved["code_dim"]))
    checkpoint.load_state(path, graph, saved["model"], "model")
    graph.to(device).eval()
    return Avatar(graph=graph, expression_mean=saved["expression_mean"].to(device),
                  expression_std=saved["expression_std"].to(device),
                  background=saved["background"].to(device),
                  face_model=saved.get("face_model", {}),
                  dataset_reference={k: saved.get(k) for k in ("dataset", "dataset_digest")},
                  step=int(saved["step"]), path=Path(path),
                  code_source=_code_source(saved, path),
                  refiner=saved.get("refiner_config", {"name": NO_REFINER})["name"])


def _code_source(saved, path) -> str:
    from framework.data.schema import CODE_SOURCES

    source = saved.get("code_source", "fit")
    if source not in CODE_SOURCES:
        raise InputError(f"checkpoint {path}: code_source {source!r} is not one of "
                         f"{', '.join(CODE_SOURCES)}")
    return source
