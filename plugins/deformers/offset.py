"""Per-point offset deformer (D-NeRF style): x_canonical = x + MLP(enc(x), enc(e))."""

from dataclasses import dataclass
from typing import Any, Optional

import torch

from framework.core.registry import register
from plugins.deformers.common import ConditionedMLP, LearnedDeformer, LearnedDeformerConfig


@register("deformer", "offset")
class OffsetDeformer(LearnedDeformer):
    """x + MLP(enc(x), enc(e)); zero-initialised output, so training starts at the identity.

    Costs one MLP evaluation per sample. ``prepare(code)`` only stores the code: its first-layer
    features are one row per call, recomputed each time, so they never go stale while training.
    """

    @dataclass
    class Config(LearnedDeformerConfig):
        pass

    def __init__(self, cfg: Config, aabb: Any, code_dim: int):
        super().__init__(cfg, aabb, code_dim)
        self.mlp = ConditionedMLP(cfg, code_dim, out_dim=3)

    def warp(self, x: torch.Tensor, code: Optional[torch.Tensor]) -> torch.Tensor:
        code_features = self.mlp.embed_code(self._prepared_code[None] if code is None else code)
        offset = self.mlp.head(self.mlp.embed_pos(self.to_unit(x)) + code_features)
        return x + offset * self.scale
