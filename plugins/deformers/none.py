"""The identity deformer: for rigid scenes (a static object, a frozen face)."""

from dataclasses import dataclass
from typing import Any, Optional

import torch

from framework.core.contracts import Deformer
from framework.core.registry import ComponentConfig, register
from plugins.deformers.common import check_points


@register("deformer", "none")
class NoDeformer(Deformer):
    """x_canonical = x: no parameters, no cost; ``rigid`` is True so the graph can skip it."""

    rigid = True

    @dataclass
    class Config(ComponentConfig):
        pass

    def __init__(self, cfg: Config, aabb: Any = None, code_dim: int = 0):
        super().__init__()

    def forward(self, x: torch.Tensor, code: Optional[torch.Tensor] = None):
        check_points(x, finite=False)  # shape only: the identity costs nothing
        return x, {}
