"""Instant-NGP multiresolution hash encoding (Mueller et al., 2022), in pure PyTorch.

Level ``l`` of ``L`` is a grid of ``N_l = floor(N_min * b^l)`` cells per axis over the unit
cube, with ``b = exp((ln N_max - ln N_min) / (L - 1))``; each of its ``(N_l + 1)^3`` vertices
owns ``F`` features. Levels whose vertices fit in the table size ``T = 2^log2_table_size`` are
stored densely (vertex ``(i, j, k)`` at ``i + j (N+1) + k (N+1)^2``, no collisions); finer levels
hash ``(i * 1) ^ (j * 2654435761) ^ (k * 805459861) mod T``, which equals the reference's uint32
arithmetic because ``T`` is a power of two (the low 32 bits of an int64 product are the uint32
product). Features are trilinearly interpolated from the 8 corners of the point's cell and the
levels concatenated: ``out_dim = L * F``.

Inputs live in the unit cube. Points outside are clamped onto it (``outside: clamp``, they take
the value of the nearest face) or encode to zero (``outside: zero``).

``kernels: warp`` (the default) runs the encoding and its gradients (into the table and the
input points) as fused NVIDIA Warp kernels (``framework/kernels/hash_encoding.py``, float32 and
float64); ``kernels: torch`` runs the pure-PyTorch path below, which stays the reference and the
fallback (and is what ONNX export and ``torch.compile`` tracing see).

Speed of the torch path on CPU (see STACK-NOTES): all levels are computed at once (one gather of
``[N, L, 8]`` rows); the per-axis contributions are formed once and combined per corner; the
8-corner weighted sum is written out (a ``.sum`` over the corner axis made Inductor misplace its
OpenMP loop). ``compile: true`` wraps that kernel in ``torch.compile``; inputs are processed in
chunks of ``chunk_size`` points, which bounds the ``[chunk, L, 8, F]`` intermediates. Both apply
to ``kernels: torch`` only (the Warp kernels have no intermediates to bound).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import List

import torch
from torch import nn

from framework.core.contracts import Encoder
from framework.core.errors import ConfigError
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import Rule, at_least, check_ranges, one_of, within
from framework.core.config import KERNELS

PRIMES = (1, 2654435761, 805459861)
_OUTSIDE = ("clamp", "zero")


def level_resolutions(num_levels: int, base: int, finest: int) -> List[int]:
    """Cells per axis of each level: ``floor(N_min * b^l)`` with the growth ``b`` derived."""
    if num_levels == 1:
        return [base]
    growth = math.exp((math.log(finest) - math.log(base)) / (num_levels - 1))
    # the small epsilon keeps floor(N_min * b^(L-1)) == N_max despite rounding in exp/log
    return [int(math.floor(base * growth ** level * (1 + 1e-12))) for level in range(num_levels)]


def _corners(a0: torch.Tensor, a1: torch.Tensor, op) -> torch.Tensor:
    """Combine per-axis contributions of the lower (a0) and upper (a1) vertex into the 8
    corners' indices ``[..., 8]``, corner ``c = cx + 2 cy + 4 cz``."""
    x0, y0, z0 = a0.unbind(-1)
    x1, y1, z1 = a1.unbind(-1)
    xy = (op(x0, y0), op(x1, y0), op(x0, y1), op(x1, y1))
    return torch.stack([op(v, z0) for v in xy] + [op(v, z1) for v in xy], dim=-1)


@register("encoder", "hash")
class HashEncoder(Encoder):
    """Instant-NGP multiresolution hash grid: L levels x F features, trilinear, unit cube."""

    @dataclass
    class Config(ComponentConfig):
        #: defaults are sized for a head on a CPU (a 0.3 m box, 224 px views: the finest level
        #: is ~0.6 mm); conf/encoder/hash_large.yaml has Instant-NGP's GPU sizes.
        num_levels: int = 8
        #: features each level's table stores per entry.
        features_per_level: int = 2
        #: log2 of each level's table entries (a finer level's cells hash into it).
        log2_table_size: int = 16
        #: cells per side of the coarsest level.
        base_resolution: int = 16
        #: cells per side of the finest level (levels grow geometrically between).
        max_resolution: int = 512
        #: points outside the unit cube: clamp onto it, or encode to zero.
        outside: str = "clamp"
        #: torch path: points per kernel call (bounds the [chunk, L, 8, F] intermediates).
        chunk_size: int = 262144
        #: torch path: wrap the kernel in torch.compile (fast on CPU; first call compiles).
        compile: bool = False
        #: warp: fused Warp kernels (forward + backward); torch: the PyTorch reference path.
        kernels: str = "warp"

        def __post_init__(self):
            base = self.base_resolution
            check_ranges("encoder", self, num_levels=at_least(1),
                         features_per_level=at_least(1), base_resolution=at_least(1),
                         chunk_size=at_least(1), log2_table_size=within(1, 30),
                         max_resolution=Rule(lambda v: v >= base,
                                             f">= base_resolution ({base})"),
                         outside=one_of(_OUTSIDE), kernels=one_of(KERNELS))

    domain = (0.0, 1.0)

    def __init__(self, cfg: Config, in_dim: int):
        super().__init__()
        if in_dim != 3:
            raise ConfigError(f"encoder 'hash' encodes 3-D points; got in_dim={in_dim}")
        self.cfg = cfg
        self.in_dim = 3
        self.out_dim = cfg.num_levels * cfg.features_per_level
        table = 2 ** cfg.log2_table_size
        self.resolutions = level_resolutions(cfg.num_levels, cfg.base_resolution,
                                             cfg.max_resolution)
        sizes = [min(table, (n + 1) ** 3) for n in self.resolutions]
        self.num_dense = sum((n + 1) ** 3 <= table for n in self.resolutions)
        offsets = list(itertools.accumulate(sizes[:-1], initial=0))
        dense_strides = [[1, n + 1, (n + 1) ** 2] for n in self.resolutions[:self.num_dense]]
        hash_strides = [list(PRIMES)] * (cfg.num_levels - self.num_dense)
        self.register_buffer("_res", torch.tensor(self.resolutions), persistent=False)
        self.register_buffer("_offsets", torch.tensor(offsets), persistent=False)
        self.register_buffer("_strides", torch.tensor(dense_strides + hash_strides),
                             persistent=False)
        self.table_mask = table - 1
        self.embeddings = nn.Parameter(
            torch.empty(sum(sizes), cfg.features_per_level).uniform_(-1e-4, 1e-4))
        self._kernel = torch.compile(self._encode, dynamic=True) if cfg.compile else self._encode
        #: the implementation ``kernels`` names, chosen once here (tracing for ONNX or
        #: torch.compile takes the PyTorch path whatever it is: Warp kernels do not trace)
        self._encode_points = self._fused if cfg.kernels == "warp" else self._reference

    def level_indices(self, x: torch.Tensor):
        """Table rows ``[N, L, 8]`` of each point's 8 cell corners per level, and the point's
        position inside its cell ``[N, L, 3]`` in [0, 1] (the trilinear weights)."""
        pos = x[:, None, :] * self._res.to(x.dtype)[:, None]  # [N, L, 3]
        cell = torch.minimum(pos.floor(), (self._res - 1).to(x.dtype)[:, None])
        frac = pos - cell
        lo = cell.long()
        a0, a1 = lo * self._strides, (lo + 1) * self._strides
        d = self.num_dense
        dense = _corners(a0[:, :d], a1[:, :d], torch.add)
        hashed = _corners(a0[:, d:], a1[:, d:], torch.bitwise_xor) & self.table_mask
        rows = torch.cat([dense, hashed], dim=1) + self._offsets[:, None]
        return rows, frac

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        rows, frac = self.level_indices(x)
        n, levels = x.shape[0], self.cfg.num_levels
        f = self.embeddings.index_select(0, rows.flatten()).view(n, levels, 8, -1)
        wx1, wy1, wz1 = frac.unbind(-1)
        wx0, wy0, wz0 = 1 - wx1, 1 - wy1, 1 - wz1
        w00, w10, w01, w11 = wx0 * wy0, wx1 * wy0, wx0 * wy1, wx1 * wy1
        out = (f[:, :, 0] * (w00 * wz0)[..., None] + f[:, :, 1] * (w10 * wz0)[..., None]
               + f[:, :, 2] * (w01 * wz0)[..., None] + f[:, :, 3] * (w11 * wz0)[..., None]
               + f[:, :, 4] * (w00 * wz1)[..., None] + f[:, :, 5] * (w10 * wz1)[..., None]
               + f[:, :, 6] * (w01 * wz1)[..., None] + f[:, :, 7] * (w11 * wz1)[..., None])
        return out.flatten(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        inside = ((x >= 0) & (x <= 1)).all(dim=1, keepdim=True)
        xc = x.clamp(0.0, 1.0)
        if torch.compiler.is_exporting():  # one graph for any N (ONNX): its caller chunks
            out = self._encode(xc)
        elif torch.compiler.is_compiling():
            out = self._reference(xc)
        else:
            out = self._encode_points(xc)
        return out * inside if self.cfg.outside == "zero" else out

    def _fused(self, x: torch.Tensor) -> torch.Tensor:
        """The Warp kernels (framework/kernels/hash_encoding.py), forward and backward."""
        from framework.kernels.hash_encoding import hash_encode

        return hash_encode(x, self.embeddings, self._res, self._offsets, self.num_dense,
                           self.cfg.log2_table_size)

    def _reference(self, x: torch.Tensor) -> torch.Tensor:
        """The PyTorch path in ``chunk_size`` pieces (bounding its [N, L, 8, F] intermediates)."""
        return torch.cat([self._kernel(c) for c in x.split(self.cfg.chunk_size)]) \
            if x.shape[0] else x.new_zeros(0, self.out_dim)
