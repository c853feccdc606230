"""The radiance-field MLP: density from the position encoding, colour from geometry features,
view direction and (optionally) the expression code.

``x`` (canonical, i.e. after the deformer) is normalised from the scene AABB into the position
encoder's ``domain``; the density head outputs ``1 + geo_feat_dim`` numbers: raw density and
the features the colour head sees. Density goes through a stable activation:

- ``trunc_exp``: ``exp`` with its input clamped to ``TRUNC_EXP_MAX`` in the forward pass and in
  the gradient, so neither overflows (Instant-NGP's choice; sharp surfaces train fast),
- ``softplus``: bounded slope, gentler but slower to reach opaque.

Colour is a widened sigmoid with a saturation guard (``plugins/fields/heads.py``).
``dir_encoder`` / ``code_encoder`` are nested encoder slots; a ``null`` ``dir_encoder`` makes
colour view-independent, a ``null`` ``code_encoder`` passes the raw code.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import torch

from framework.core.contracts import Encoder, SplitField, check_tensor
from framework.core.errors import ConfigError, InputError
from framework.core.registry import ComponentConfig, build, register
from framework.core.ranges import at_least, check_ranges, one_of
from framework.geometry.aabb import check_aabb, normalize
from plugins.fields.heads import ACTIVATIONS, ColorHead, ColorHeadConfig, mlp


@register("field", "nerf")
class NerfField(SplitField):
    """Density MLP on the position encoding, colour MLP on features + view dir (+ expression)."""

    @dataclass
    class Config(ComponentConfig):
        #: hidden units of the density MLP.
        hidden_dim: int = 64
        #: hidden layers of the density MLP.
        num_layers: int = 2
        #: geometry features the density MLP hands the colour head (besides density).
        geo_feat_dim: int = 15
        #: hidden units of the colour head.
        color_hidden_dim: int = 64
        #: hidden layers of the colour head.
        color_num_layers: int = 2
        #: raw output -> density (trunc_exp: Instant-NGP's clamped exponential).
        density_activation: str = "trunc_exp"
        #: condition the density head on the expression code (NeRFace-style, no deformer).
        density_code: bool = False
        #: condition the colour head on the expression code (wrinkles, mouth interior).
        color_code: bool = True
        #: the colour head's view-direction encoder (a registry slot).
        dir_encoder: Any = None
        #: the encoder of the code where a head takes it (a registry slot).
        code_encoder: Any = None

        def __post_init__(self):
            check_ranges("field", self, hidden_dim=at_least(1), color_hidden_dim=at_least(1),
                         num_layers=at_least(0), color_num_layers=at_least(0),
                         geo_feat_dim=at_least(0), density_activation=one_of(ACTIVATIONS))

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
        self.density_code = cfg.density_code and code_dim > 0
        self.density_depends_on_code = self.density_code
        self.code_encoder = (build("encoder", cfg.code_encoder, where="field.code_encoder",
                                   in_dim=code_dim)
                             if self.density_code and cfg.code_encoder is not None else None)
        code_out = 0 if not self.density_code else (
            self.code_encoder.out_dim if self.code_encoder is not None else code_dim)
        self.density_net = mlp(pos_encoder.out_dim + code_out, cfg.hidden_dim, cfg.num_layers,
                               1 + cfg.geo_feat_dim)
        self.color_head = ColorHead(ColorHeadConfig(
            cfg.geo_feat_dim, cfg.color_hidden_dim, cfg.color_num_layers, cfg.color_code,
            cfg.dir_encoder, cfg.code_encoder), code_dim)
        self.activation = cfg.density_activation

    def _code(self, code: Optional[torch.Tensor], n: int) -> Optional[torch.Tensor]:
        """The checked code ``[n, C]`` (a single code ``[C]`` is shared by all points)."""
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
        return code

    def raw_geometry(self, x: torch.Tensor, code: Optional[torch.Tensor] = None
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Raw density ``[N]`` and the colour head's input ``[N, geo_feat_dim]``."""
        check_tensor("field x", x, (None, 3))
        if self.density_code or code is not None:  # density needs no code unless conditioned
            code = self._code(code, x.shape[0])
        h = self.pos_encoder(normalize(x, self.aabb, self.pos_encoder.domain))
        if self.density_code:
            h = torch.cat([h, self.code_encoder(code) if self.code_encoder is not None
                           else code], dim=1)
        raw = self.density_net(h)
        return raw[:, 0], raw[:, 1:]

    def density_activation(self, raw: torch.Tensor) -> torch.Tensor:
        return ACTIVATIONS[self.activation](raw)

    def color(self, geo: torch.Tensor, dirs: torch.Tensor,
              code: Optional[torch.Tensor] = None) -> torch.Tensor:
        """RGB ``[N, 3]`` from :meth:`geometry`'s features, view directions and the code."""
        return self.color_head(geo, dirs, self._code(code, geo.shape[0]))
