"""The radiance-field MLP: density from the position encoding, colour from geometry features,
view direction and (optionally) the expression code.

``x`` (canonical, i.e. after the deformer) is normalised from the scene AABB into the position
encoder's ``domain``; the density head outputs ``1 + geo_feat_dim`` numbers: raw density and
the features the colour head sees. Density goes through a stable activation:

- ``trunc_exp``: ``exp`` with its input clamped to ``TRUNC_EXP_MAX`` in the forward pass and in
  the gradient, so neither overflows (Instant-NGP's choice; sharp surfaces train fast),
- ``softplus``: bounded slope, gentler but slower to reach opaque.

Colour is a sigmoid. ``dir_encoder`` / ``code_encoder`` are nested encoder slots; a ``null``
``dir_encoder`` makes colour view-independent, a ``null`` ``code_encoder`` passes the raw code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import torch
from torch import nn

from framework.core.contracts import Encoder, Field, check_tensor
from framework.core.errors import ConfigError, InputError
from framework.geometry.aabb import check_aabb, normalize
from framework.core.registry import ComponentConfig, build, register

#: exp(15) ~ 3.3e6 per scene unit: opaque at any practical step size, far from float32 overflow.
TRUNC_EXP_MAX = 15.0
_ACTIVATIONS = ("trunc_exp", "softplus")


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


def mlp(in_dim: int, hidden: int, layers: int, out_dim: int) -> nn.Sequential:
    """``layers`` hidden ReLU layers of width ``hidden``, then a linear output layer."""
    dims = [in_dim] + [hidden] * layers
    blocks = []
    for a, b in zip(dims[:-1], dims[1:]):
        blocks += [nn.Linear(a, b), nn.ReLU(inplace=True)]
    return nn.Sequential(*blocks, nn.Linear(dims[-1], out_dim))


@register("field", "nerf")
class NerfField(Field):
    """Density MLP on the position encoding, colour MLP on features + view dir (+ expression)."""

    @dataclass
    class Config(ComponentConfig):
        hidden_dim: int = 64
        num_layers: int = 2
        geo_feat_dim: int = 15
        color_hidden_dim: int = 64
        color_num_layers: int = 2
        density_activation: str = "trunc_exp"
        #: condition the density head on the expression code (NeRFace-style, no deformer).
        density_code: bool = False
        #: condition the colour head on the expression code (wrinkles, mouth interior).
        color_code: bool = True
        dir_encoder: Any = None
        code_encoder: Any = None

        def __post_init__(self):
            for key in ("hidden_dim", "color_hidden_dim"):
                if getattr(self, key) < 1:
                    raise ConfigError(f"field.{key} must be >= 1, got {getattr(self, key)}")
            for key in ("num_layers", "color_num_layers", "geo_feat_dim"):
                if getattr(self, key) < 0:
                    raise ConfigError(f"field.{key} must be >= 0, got {getattr(self, key)}")
            if self.density_activation not in _ACTIVATIONS:
                raise ConfigError(f"field.density_activation '{self.density_activation}' is "
                                  f"not one of {', '.join(_ACTIVATIONS)}")

    def __init__(self, cfg: Config, pos_encoder: Encoder, aabb, code_dim: int = 0):
        super().__init__()
        if pos_encoder.in_dim != 3:
            raise ConfigError(f"field: the position encoder must take 3-D points, "
                              f"got in_dim={pos_encoder.in_dim}")
        if code_dim < 0:
            raise ConfigError(f"field: code_dim must be >= 0, got {code_dim}")
        self.cfg = cfg
        self.code_dim = code_dim
        self.register_buffer("aabb", check_aabb(aabb).float(), persistent=False)
        self.pos_encoder = pos_encoder
        self.dir_encoder = (build("encoder", cfg.dir_encoder, where="field.dir_encoder", in_dim=3)
                            if cfg.dir_encoder is not None else None)
        uses_code = code_dim > 0 and (cfg.density_code or cfg.color_code)
        self.code_encoder = (build("encoder", cfg.code_encoder, where="field.code_encoder",
                                   in_dim=code_dim)
                             if uses_code and cfg.code_encoder is not None else None)
        code_out = 0 if not uses_code else (
            self.code_encoder.out_dim if self.code_encoder is not None else code_dim)
        self.density_code = cfg.density_code and code_out > 0
        self.color_code = cfg.color_code and code_out > 0
        self.density_net = mlp(pos_encoder.out_dim + code_out * self.density_code,
                               cfg.hidden_dim, cfg.num_layers, 1 + cfg.geo_feat_dim)
        dir_out = self.dir_encoder.out_dim if self.dir_encoder is not None else 0
        self.color_net = mlp(cfg.geo_feat_dim + dir_out + code_out * self.color_code,
                             cfg.color_hidden_dim, cfg.color_num_layers, 3)
        self.activation = trunc_exp if cfg.density_activation == "trunc_exp" \
            else nn.functional.softplus

    def _code(self, code: Optional[torch.Tensor], n: int) -> Optional[torch.Tensor]:
        """The encoded code ``[n, *]`` (a single code ``[C]`` is shared by all points)."""
        if self.code_dim == 0:
            if code is not None:
                raise InputError(f"field was built without an expression code (code_dim=0) "
                                 f"but got code of shape {list(code.shape)}")
            return None
        if code is None:
            raise InputError(f"field needs an expression code [N, {self.code_dim}] or "
                             f"[{self.code_dim}]; got None")
        if code.ndim == 1:
            check_tensor("field code", code, (self.code_dim,))
            code = code.expand(n, -1)
        check_tensor("field code", code, (n, self.code_dim))
        if not (self.density_code or self.color_code):
            return None
        return self.code_encoder(code) if self.code_encoder is not None else code

    def _geometry(self, x: torch.Tensor, code: Optional[torch.Tensor]
                  ) -> Tuple[torch.Tensor, torch.Tensor, Optional[torch.Tensor]]:
        check_tensor("field x", x, (None, 3))
        enc_code = self._code(code, x.shape[0])
        h = self.pos_encoder(normalize(x, self.aabb, self.pos_encoder.domain))
        if self.density_code:
            h = torch.cat([h, enc_code], dim=1)
        raw = self.density_net(h)
        return self.activation(raw[:, 0]), raw[:, 1:], enc_code

    def density(self, x: torch.Tensor, code: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self._geometry(x, code)[0]

    def geometry(self, x: torch.Tensor, code: Optional[torch.Tensor] = None
                 ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Density ``[N]`` and the colour head's geometry input ``[N, geo_feat_dim]``: with
        :meth:`color`, ``forward`` in two halves, so a renderer can shade samples whose
        geometry its early-termination pass already computed (no second encoding)."""
        sigma, geo, _ = self._geometry(x, code)
        return sigma, geo

    def color(self, geo: torch.Tensor, dirs: torch.Tensor,
              code: Optional[torch.Tensor] = None) -> torch.Tensor:
        """RGB ``[N, 3]`` from :meth:`geometry`'s features, view directions and the code."""
        enc_code = self._code(code, geo.shape[0]) if self.color_code else None
        return self._color(geo, dirs, enc_code)

    def forward(self, x: torch.Tensor, dirs: torch.Tensor,
                code: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        sigma, geo, enc_code = self._geometry(x, code)
        return sigma, self._color(geo, dirs, enc_code)

    def _color(self, geo: torch.Tensor, dirs: torch.Tensor, enc_code: Optional[torch.Tensor]
               ) -> torch.Tensor:
        check_tensor("field dirs", dirs, (geo.shape[0], 3))
        parts = [geo]
        if self.dir_encoder is not None:
            parts.append(self.dir_encoder(dirs))
        if self.color_code:
            parts.append(enc_code)
        return torch.sigmoid(self.color_net(torch.cat(parts, dim=1)))
