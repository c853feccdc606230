"""Per-point offset deformer (D-NeRF style): x_canonical = x + MLP(enc(x), enc(e))."""

from dataclasses import dataclass
from typing import Any

import torch

from framework.core.registry import register
from plugins.deformers.common import ConditionedMLP, LearnedDeformer, LearnedDeformerConfig


@register("deformer", "offset")
class OffsetDeformer(LearnedDeformer):
    """x + MLP(enc(x), enc(e)); zero-initialised output, so training starts at the identity.

    Costs one MLP evaluation per sample. Its per-frame state is the code's first-layer
    features (one row), so the live path skips the code branch per sample.
    """

    @dataclass
    class Config(LearnedDeformerConfig):
        pass

    def __init__(self, cfg: Config, aabb: Any, code_dim: int):
        super().__init__(cfg, aabb, code_dim)
        self.mlp = ConditionedMLP(cfg, code_dim, out_dim=3)

    def warp(self, x: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        return self._offset(x, self.mlp.embed_code(code))

    def frame_state(self, code: torch.Tensor) -> torch.Tensor:
        """The code's first-layer contribution ``[1, W]``: computed once per frame."""
        self.check_code(code)
        features = self.mlp.embed_code(code[None])
        if isinstance(features, float):  # no code input: nothing per frame but a zero row
            return code.new_zeros(1, self.cfg.width)
        return features

    def warp_with_state(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        return self._offset(x, state)

    def _offset(self, x: torch.Tensor, code_features) -> torch.Tensor:
        offset = self.mlp.head(self.mlp.embed_pos(self.to_unit(x)) + code_features)
        return x + offset * self.scale
