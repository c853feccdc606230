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


#: mip-NeRF's widened sigmoid, ``(1 + 2 pad) sigmoid(x) - pad``: 0 and 1 are reached at a
#: finite pre-activation (about +-6.9), so a black or white pixel does not pull it to infinity.
COLOR_PAD = 1e-3
#: pre-activations beyond +-COLOR_MARGIN get a restoring gradient (:class:`_GuardedSigmoid`).
COLOR_MARGIN = 7.0
#: its strength, as the weight of the penalty it stands for.
COLOR_GUARD_WEIGHT = 1.0


def widened_sigmoid(x: torch.Tensor) -> torch.Tensor:
    return (1.0 + 2.0 * COLOR_PAD) * torch.sigmoid(x) - COLOR_PAD


class _GuardedSigmoid(torch.autograd.Function):
    """The widened sigmoid whose backward also carries the gradient of the saturation penalty
    ``w/2 * mean((x - clamp(x, -m, m))^2)``.

    Why: early in training the opacity is low, every pixel is too dark, and every colour is
    pushed up; a plain sigmoid's gradient vanishes as it saturates, but Adam divides by that
    vanishing gradient's own scale (eps 1e-15), so its steps stay full-sized and carry the
    pre-activations to 60-350, where ``sigmoid`` is exactly 1.0 in float32 and the head never
    learns again (issue 19: a turning real clip trained to a white head, R = G = B = opacity).
    The penalty's gradient does not vanish, so the head cannot leave the range where it learns.
    It is applied in the backward so that every field sharing :class:`ColorHead` (nerf, baked)
    gets it without plumbing a loss term through the field contract.
    """

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return widened_sigmoid(x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        s = torch.sigmoid(x)
        excess = x - x.clamp(-COLOR_MARGIN, COLOR_MARGIN)
        return grad * (1.0 + 2.0 * COLOR_PAD) * s * (1.0 - s) + \
            (COLOR_GUARD_WEIGHT / max(x.numel(), 1)) * excess


def color_activation(x: torch.Tensor) -> torch.Tensor:
    """Colour from the head's pre-activation: the widened sigmoid, with the saturation guard's
    gradient when autograd is recording (inference and ONNX export trace the plain ops)."""
    if torch.is_grad_enabled() and x.requires_grad:
        return _GuardedSigmoid.apply(x)
    return widened_sigmoid(x)


class ColorHead(nn.Module):
    """``rgb [N, 3] = color_activation(MLP([features, enc(dir), enc(code)]))``."""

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
        return color_activation(self.net(torch.cat(parts, dim=1)))
