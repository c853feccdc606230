"""What the learned deformers share: input checks, the head box, the code-conditioned MLP, and
the regularisers (displacement magnitude, divergence), so ``offset`` and ``dq_grid`` differ only
in how they turn the MLP's output into a warp.
"""

from __future__ import annotations

from abc import abstractmethod
from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

import torch
from torch import nn

from framework.core.contracts import AuxLosses, Deformer, check_tensor
from framework.core.errors import ConfigError, InputError
from framework.core.registry import ComponentConfig, build
from framework.core.ranges import at_least, check_ranges, one_of

#: A warp ``(x [N,3], code [N,C]) -> x_canonical [N,3]``.
Warp = Callable[[torch.Tensor, Optional[torch.Tensor]], torch.Tensor]


def parse_aabb(aabb: Any) -> torch.Tensor:
    """The head box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` as a float tensor, checked."""
    try:
        box = torch.as_tensor(aabb, dtype=torch.get_default_dtype()).detach().flatten().cpu()
    except (TypeError, ValueError, RuntimeError) as err:
        raise ConfigError(f"deformer aabb must be 6 numbers (xmin..zmax), got {aabb!r}: {err}") \
            from None
    if box.numel() != 6 or not torch.isfinite(box).all() or not (box[3:] > box[:3]).all():
        raise ConfigError(f"deformer aabb must be 6 finite numbers xmin,ymin,zmin,xmax,ymax,zmax "
                          f"with max > min on every axis, got {box.tolist()}")
    return box


def check_points(x: Any, finite: bool = True) -> None:
    """``x`` must be a floating ``[N, 3]`` tensor (and finite, unless ``finite`` is False)."""
    check_tensor("deformer points", x, (None, 3), finite=finite)
    if not x.is_floating_point():
        raise InputError(f"deformer points must be floating point, got {x.dtype}")


@dataclass
class LearnedDeformerConfig(ComponentConfig):
    """Fields every learned deformer has. Encoders are registry slots; None means ``identity``
    (the YAML fills in the real defaults)."""

    #: the encoder of the point (a registry slot; the YAML names it).
    pos_encoder: Any = None
    #: the encoder of the expression code (a registry slot; the YAML names it).
    code_encoder: Any = None
    #: hidden units per layer of the MLP.
    width: int = 128
    #: hidden layers of the MLP
    depth: int = 3
    #: weight of mean |displacement|^p (displacement in units of the half box size); 0 = off
    magnitude_weight: float = 1e-3
    #: "l1" or "l2"
    magnitude_norm: str = "l2"
    #: weight of mean div(displacement)^2 (penalises local volume change); 0 = off (costs 3
    #: extra backward passes on the sampled subset)
    divergence_weight: float = 0.0
    #: points (drawn with replacement) the divergence is evaluated on per call
    divergence_samples: int = 1024

    def __post_init__(self) -> None:
        check_ranges("deformer", self, width=at_least(1), depth=at_least(1),
                     magnitude_weight=at_least(0), magnitude_norm=one_of(("l1", "l2")),
                     divergence_weight=at_least(0), divergence_samples=at_least(1))


class ConditionedMLP(nn.Module):
    """``MLP(enc(p), enc(e))`` with the first layer split into a position part and a code part.

    The split is the same maths as one layer on the concatenation, but the code part can be
    computed once per distinct code and broadcast, so a frame's code costs one row, not N.
    The output layer starts at zero: the deformer starts as the identity.
    """

    def __init__(self, cfg: LearnedDeformerConfig, code_dim: int, out_dim: int):
        super().__init__()
        self.pos_encoder = build("encoder", cfg.pos_encoder or "identity",
                                 where="deformer.pos_encoder", in_dim=3)
        self.pos_in = nn.Linear(self.pos_encoder.out_dim, cfg.width)
        self.code_encoder = self.code_in = None
        if code_dim > 0:
            self.code_encoder = build("encoder", cfg.code_encoder or "identity",
                                      where="deformer.code_encoder", in_dim=code_dim)
            self.code_in = nn.Linear(self.code_encoder.out_dim, cfg.width, bias=False)
        layers: list[nn.Module] = [nn.ReLU()]
        for _ in range(cfg.depth - 1):
            layers += [nn.Linear(cfg.width, cfg.width), nn.ReLU()]
        self.trunk = nn.Sequential(*layers)
        self.out = nn.Linear(cfg.width, out_dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def embed_pos(self, unit: torch.Tensor) -> torch.Tensor:
        """First-layer features of positions given in the unit box ``[0, 1]^3``."""
        lo, hi = self.pos_encoder.domain
        return self.pos_in(self.pos_encoder(lo + unit * (hi - lo)))

    def embed_code(self, code: torch.Tensor) -> torch.Tensor | float:
        """First-layer features of codes ``[..., C]`` (0 when there is no code)."""
        if self.code_in is None:
            return 0.0
        return self.code_in(self.code_encoder(code))

    def head(self, first_layer: torch.Tensor) -> torch.Tensor:
        """The rest of the MLP, from the summed first-layer features."""
        return self.out(self.trunk(first_layer))


def divergence(warp: Warp, x: torch.Tensor, code: Optional[torch.Tensor]) -> torch.Tensor:
    """Per-point ``div(warp(x) - x)`` ``[N]`` by autograd, differentiable (create_graph).

    Each output row depends only on its own input row, so the gradient of a column sum is the
    per-point diagonal of the Jacobian: three backward passes whatever N is.
    """
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        displacement = warp(x, code) - x
        return sum(torch.autograd.grad(displacement[:, i].sum(), x, create_graph=True)[0][:, i]
                   for i in range(3))


class LearnedDeformer(Deformer):
    """Base of the learned deformers: checks inputs, keeps the head box, and adds the
    configured regularisers to ``aux``. ``forward(x, code [N, C])`` always takes one code per
    point (``code_dim == 0``: None is fine); per-frame work goes through ``frame_state``."""

    def __init__(self, cfg: LearnedDeformerConfig, aabb: Any, code_dim: int):
        super().__init__()
        if isinstance(code_dim, bool) or not isinstance(code_dim, int) or code_dim < 0:
            raise ConfigError(f"deformer code_dim must be an integer >= 0, got {code_dim!r}")
        box = parse_aabb(aabb)
        self.cfg = cfg
        self.code_dim = code_dim
        self.register_buffer("box_min", box[:3].clone())
        self.register_buffer("box_max", box[3:].clone())

    @property
    def scale(self) -> torch.Tensor:
        """Half the box's longest side: network outputs are displacements in this unit, so
        learning behaves the same whatever unit the head frame uses."""
        return (self.box_max - self.box_min).max() / 2

    def to_unit(self, x: torch.Tensor) -> torch.Tensor:
        """Head-frame points to the unit box ``[0, 1]^3`` of the aabb."""
        return (x - self.box_min) / (self.box_max - self.box_min)

    def check_code(self, code: torch.Tensor) -> None:
        """One frame's code must be ``[C]`` (for ``frame_state``)."""
        check_tensor("deformer frame_state: one expression code", code, (self.code_dim,))

    @abstractmethod
    def warp(self, x: torch.Tensor, code: Optional[torch.Tensor]) -> torch.Tensor:
        """``x [N,3] -> x_canonical [N,3]`` under one code per point ``code [N,C]``."""

    def forward(self, x: torch.Tensor, code: Optional[torch.Tensor] = None):
        check_points(x)
        if code is None:
            if self.code_dim:
                raise InputError(f"deformer needs an expression code per point [N, "
                                 f"{self.code_dim}]; got None")
            code = x.new_zeros(x.shape[0], 0)
        check_tensor("deformer expression code (one row per point)", code,
                     (x.shape[0], self.code_dim))
        if code.device != x.device:
            raise InputError(f"deformer expression code is on {code.device} but the points "
                             f"are on {x.device}")
        x_canonical = self.warp(x, code)
        return x_canonical, self.regularisers(x, code, x_canonical)

    def regularisers(self, x: torch.Tensor, code: Optional[torch.Tensor],
                     x_canonical: torch.Tensor) -> AuxLosses:
        """The weighted terms for the loss; none under no_grad or while the deformer is frozen
        (nothing of it is trained: the live path and distillation should not pay for them)."""
        cfg, aux = self.cfg, {}
        if not torch.is_grad_enabled() or x.shape[0] == 0 or \
                not any(p.requires_grad for p in self.parameters()):
            return aux
        if cfg.magnitude_weight > 0:
            d = (x_canonical - x) / self.scale
            size = d.abs().sum(-1) if cfg.magnitude_norm == "l1" else d.square().sum(-1)
            aux["deformer.magnitude"] = cfg.magnitude_weight * size.mean()
        if cfg.divergence_weight > 0:
            pick = torch.randint(x.shape[0], (cfg.divergence_samples,), device=x.device)
            div = divergence(self.warp, x[pick], code[pick])
            aux["deformer.divergence"] = cfg.divergence_weight * div.square().mean()
        return aux


def unique_codes(code: torch.Tensor) -> "tuple[torch.Tensor, torch.Tensor]":
    """Distinct rows of ``code [N, C]`` and each row's index into them.

    The common case (one frame's code for the whole batch) costs one comparison; otherwise
    ``torch.unique``. The distinct rows are gathered from ``code`` itself (first occurrence), so
    they stay differentiable: a group of identical rows receives its total gradient in its first
    row, which is exact for codes gathered from a per-frame table (how learned codes are held).
    """
    n = code.shape[0]
    if n == 0 or bool((code == code[:1]).all()):
        return code[:1], torch.zeros(n, dtype=torch.long, device=code.device)
    # Rows -> 1-D keys by a fixed random projection (float64): equal rows give equal keys
    # exactly, distinct rows collide with negligible probability, and sorting N scalars is far
    # cheaper than torch.unique(dim=0), which copies row by row (~0.4 s for 55k rows).
    projection = torch.randn(code.shape[1], generator=torch.Generator().manual_seed(0),
                             dtype=torch.float64).to(code.device)
    _, inverse = torch.unique(code.detach().double() @ projection, return_inverse=True)
    first = torch.full((int(inverse.max()) + 1,), n, dtype=torch.long, device=code.device)
    first = first.scatter_reduce(0, inverse, torch.arange(n, device=code.device), "amin")
    return code[first], inverse


def as_points(value: Sequence | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Head-frame points ``[P, 3]`` on ``like``'s device and dtype, checked."""
    points = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    check_tensor("deformer activation points", points, (None, 3))
    return points
