"""Identity encoder: passes values through (optionally scaled), e.g. for expression codes."""

from dataclasses import dataclass

import torch

from framework.core.contracts import Encoder
from framework.core.ranges import Rule, check_ranges
from framework.core.registry import ComponentConfig, register


@register("encoder", "identity")
class IdentityEncoder(Encoder):
    """x -> scale * x: no parameters, no cost; the baseline every encoder is measured against."""

    @dataclass
    class Config(ComponentConfig):
        #: the factor the values are multiplied by (non-zero).
        scale: float = 1.0

        def __post_init__(self) -> None:
            check_ranges("encoder", self, scale=Rule(lambda v: v != 0, "non-zero"))

    def __init__(self, cfg: Config, in_dim: int):
        super().__init__()
        self.in_dim = self.out_dim = in_dim
        self.scale = cfg.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale
