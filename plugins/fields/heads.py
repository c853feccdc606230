"""What the radiance fields share: the stable density activation, the MLP builder, and the colour
head -- one module, so a baked field shades with the very head its teacher trained (handed over
by ``SplitField.color_head``), not with a copy of its code.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Dict, Optional

import torch
from torch import nn

from framework.core.contracts import check_tensor
from framework.core.errors import InputError
from framework.core.registry import build

#: exp(15) ~ 3.3e6 per scene unit: opaque at any practical step size, far from float32 overflow.
TRUNC_EXP_MAX = 15.0


class _TruncExp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        y = torch.exp(x.clamp(max=TRUNC_EXP_MAX))
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return grad * y  # exp'(x) = exp(x), with the same clamp: the gradient cannot overflow


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    """``exp(min(x, 15))`` whose gradient is also evaluated at the clamped input."""
    return _TruncExp.apply(x)


#: density activations by name: what a field declares (``SplitField.activation``) and a baked
#: field built from it reuses.
ACTIVATIONS = {"trunc_exp": trunc_exp, "softplus": nn.functional.softplus}


def mlp(in_dim: int, hidden: int, layers: int, out_dim: int) -> nn.Sequential:
    """``layers`` hidden ReLU layers of width ``hidden``, then a linear output layer."""
    dims = [in_dim] + [hidden] * layers
    blocks = []
    for a, b in zip(dims[:-1], dims[1:]):
        blocks += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*blocks, nn.Linear(dims[-1], out_dim))


@dataclass
class ColorHeadConfig:
    """How a colour head is built: what a baked field stores to rebuild its teacher's head."""

    feature_dim: int
    hidden_dim: int
    num_layers: int
    #: condition colour on the expression code (wrinkles, mouth interior).
    color_code: bool
    #: encoder configs (registry nodes) for view direction / code; None: no direction / raw code
    dir_encoder: Any = None
    code_encoder: Any = None

    def as_dict(self) -> Dict[str, Any]:
        return asdict(self)


class ColorHead(nn.Module):
    """``rgb [N, 3] = sigmoid(MLP([features, enc(dir), enc(code)]))``."""

    def __init__(self, cfg: ColorHeadConfig, code_dim: int, where: str = "field"):
        super().__init__()
        self.cfg, self.code_dim = cfg, code_dim
        self.dir_encoder = (build("encoder", cfg.dir_encoder, where=f"{where}.dir_encoder",
                                  in_dim=3) if cfg.dir_encoder is not None else None)
        self.uses_code = cfg.color_code and code_dim > 0
        self.code_encoder = (build("encoder", cfg.code_encoder, where=f"{where}.code_encoder",
                                   in_dim=code_dim)
                             if self.uses_code and cfg.code_encoder is not None else None)
        code_out = 0 if not self.uses_code else (
            self.code_encoder.out_dim if self.code_encoder is not None else code_dim)
        dir_out = self.dir_encoder.out_dim if self.dir_encoder is not None else 0
        self.net = mlp(cfg.feature_dim + dir_out + code_out, cfg.hidden_dim, cfg.num_layers, 3)

    def forward(self, features: torch.Tensor, dirs: torch.Tensor,
                code: Optional[torch.Tensor] = None) -> torch.Tensor:
        check_tensor("colour head dirs", dirs, (features.shape[0], 3))
        parts = [features]
        if self.dir_encoder is not None:
            parts.append(self.dir_encoder(dirs))
        if self.uses_code:
            if code is None:
                raise InputError(f"colour head needs an expression code [N, {self.code_dim}]")
            code = code.expand(features.shape[0], -1) if code.ndim == 1 else code
            check_tensor("colour head code", code, (features.shape[0], self.code_dim))
            parts.append(self.code_encoder(code) if self.code_encoder is not None else code)
        return torch.sigmoid(self.net(torch.cat(parts, dim=1)))
