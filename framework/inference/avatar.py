"""A trained avatar loaded from a checkpoint: the inference graph plus what the live path needs.

The graph is rebuilt from the checkpoint's own model config (registry names and options), so
evaluate/render/stream need no training config, and a checkpoint keeps working when a class
moves between modules.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict

import torch
from omegaconf import OmegaConf

from framework.core import checkpoint
from framework.core.config import InferenceConfig, inference_options
from framework.core.errors import ConfigError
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
    #: the refiner it was trained with (``none``: no per-frame corrections)
    refiner: str = "none"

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
    from framework.core.discovery import load_plugins

    load_plugins()
    saved = checkpoint.load(path)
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
                  refiner=saved.get("refiner_config", {"name": "none"})["name"])


def _code_source(saved, path) -> str:
    from framework.data.config import CODE_SOURCES

    source = saved.get("code_source", "fit")
    if source not in CODE_SOURCES:
        raise InputError(f"checkpoint {path}: code_source {source!r} is not one of "
                         f"{', '.join(CODE_SOURCES)}")
    return source


def checkpoint_of(cfg, section: str) -> str:
    """The ``<section>.checkpoint`` a task needs, or a one-line error saying how to give it."""
    path = cfg[section].checkpoint
    if not path:
        raise ConfigError(f"task={cfg.task.name} needs {section}.checkpoint=<checkpoint.pt>")
    return str(path)


def load_for_inference(path: "str | Path", cfg) -> "tuple[Avatar, Renderer]":
    """``load_avatar`` on the configured device with the configured radiance backend
    (``inference.backend=onnx inference.onnx_model=<export dir>`` swaps in ONNX Runtime), and
    its renderer with the ``inference.*`` options: what every inference task renders with."""
    from framework.core.config import device_of
    from framework.inference.onnx_export import use_backend

    options = inference_options(cfg)
    avatar = load_avatar(path, device_of(cfg))
    use_backend(avatar, options)
    return avatar, avatar.renderer(options)
