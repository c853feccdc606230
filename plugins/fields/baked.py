"""The baked field: a trained canonical field as a sparse grid with deferred shading (SNeRG-style).

Why: at inference the hash encoding + MLP per sample dominates a CPU frame. A bake stores, only
for the occupied cells of a grid over the scene box, per-vertex raw density and the colour head's
input features (from the trained field); a point's values are the trilinear blend of its cell's
8 vertices. Colour is not evaluated per sample: the features are composited along the ray like
colour would be, divided by the opacity, and the trained field's own colour head (the same
module, handed over by ``SplitField.color_head``) runs **once per ray** on them.

Storage (framework/geometry/grid.py): ``index [(R+1)^3]`` int32 maps a lattice vertex to its row
in the value tables, or to row 0 -- the empty row (raw density ``EMPTY_DENSITY``, zero features)
shared by every vertex outside occupied space. Only vertices of occupied cells get rows.

``bake_version`` in the config is checked when the field is built: a file of another layout
fails naming both. The baking procedure (which cells, distillation) is framework/training/bake.py.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import torch
from torch import nn

from framework.core.contracts import DeferredField, Encoder, SparseGrid, SplitField, check_tensor
from framework.core.errors import ConfigError
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import at_least, check_ranges, one_of
from framework.geometry import grid
from framework.geometry.aabb import check_aabb
from plugins.fields.heads import ACTIVATIONS, ColorHead, ColorHeadConfig

#: layout of the baked tables; bump when it changes.
BAKE_VERSION = 2
#: raw density of the empty row: exp(-30) ~ 1e-13 (either activation: ~0), transparent.
EMPTY_DENSITY = -30.0


@register("field", "baked")
class BakedField(DeferredField):
    """Sparse baked grid (raw density + features, trilinear) with a per-ray colour head."""

    @dataclass
    class Config(ComponentConfig):
        #: bake cells along each side of the scene box.
        resolution: int = 128
        #: features stored per lattice vertex (the teacher's geometry features).
        feature_dim: int = 15
        #: hidden units of the colour head (shared with the teacher's).
        color_hidden_dim: int = 64
        #: hidden layers of the colour head.
        color_num_layers: int = 2
        #: the colour head takes the expression code.
        color_code: bool = True
        #: the colour head's view-direction encoder (a registry slot).
        dir_encoder: Any = None
        #: the colour head's code encoder (a registry slot).
        code_encoder: Any = None
        #: the teacher's density activation (applied to the blended raw density).
        density_activation: str = "trunc_exp"
        #: layout version of the stored tables (checked against BAKE_VERSION).
        bake_version: int = BAKE_VERSION

        def __post_init__(self):
            if self.bake_version != BAKE_VERSION:
                raise ConfigError(f"field.bake_version={self.bake_version}: this bake file has "
                                  f"another layout; this Roundtable reads version {BAKE_VERSION} "
                                  "(bake the checkpoint again with task=bake)")
            check_ranges("field", self, resolution=at_least(1), color_hidden_dim=at_least(1),
                         feature_dim=at_least(0), color_num_layers=at_least(0),
                         density_activation=one_of(ACTIVATIONS))

    def __init__(self, cfg: Config, aabb, code_dim: int = 0, pos_encoder: Optional[Encoder] = None):
        super().__init__()
        del pos_encoder  # the grid replaces the position encoding
        self.cfg, self.code_dim, self.res = cfg, code_dim, cfg.resolution
        self.register_buffer("aabb", check_aabb(aabb).float(), persistent=False)
        self.color_head = ColorHead(ColorHeadConfig(
            cfg.feature_dim, cfg.color_hidden_dim, cfg.color_num_layers, cfg.color_code,
            cfg.dir_encoder, cfg.code_encoder), code_dim)
        self.register_buffer("index", torch.zeros((cfg.resolution + 1) ** 3, dtype=torch.int32))
        self.density_table = nn.Parameter(torch.full((1,), EMPTY_DENSITY))
        self.feature_table = nn.Parameter(torch.zeros(1, cfg.feature_dim))

    @classmethod
    def create_from(cls, teacher: SplitField, aabb: torch.Tensor, code_dim: int,
                    resolution: int, vertices: torch.Tensor, chunk: int = 65536
                    ) -> "BakedField":
        """The bake of ``teacher`` at the lattice ``vertices`` (flat ids of the
        ``resolution^3`` grid's lattice): its raw geometry sampled there, and its colour head
        shared (the same module, so distillation fine-tunes the head the teacher trained)."""
        if teacher.density_depends_on_code:
            raise ConfigError("task=bake: a field whose density depends on the expression code "
                              "(field.density_code=true) cannot be baked into one grid")
        head = teacher.color_head.cfg
        cfg = cls.Config(name="baked", resolution=resolution, feature_dim=head.feature_dim,
                         color_hidden_dim=head.hidden_dim, color_num_layers=head.num_layers,
                         color_code=head.color_code, dir_encoder=head.dir_encoder,
                         code_encoder=head.code_encoder, density_activation=teacher.activation)
        baked = cls(cfg, aabb, code_dim).to(aabb.device)
        baked.color_head = teacher.color_head
        with torch.no_grad():
            points = baked.vertex_points(vertices)
            parts = [teacher.raw_geometry(x) for x in points.split(chunk)]
        density = torch.cat([p[0] for p in parts]) if parts else points.new_zeros(0)
        features = torch.cat([p[1] for p in parts]) if parts else points.new_zeros(0, head.feature_dim)
        baked.set_tables(vertices, density, features)
        return baked

    # -- storage
    @property
    def stored_vertices(self) -> int:
        return self.density_table.shape[0] - 1

    def vertex_points(self, vertices: torch.Tensor) -> torch.Tensor:
        """World points ``[N, 3]`` of flat lattice vertex ids."""
        return grid.vertex_points(vertices, self.aabb, self.res)

    def set_tables(self, vertices: torch.Tensor, density: torch.Tensor,
                   features: torch.Tensor) -> None:
        """Store raw density ``[V]`` and features ``[V, F]`` for flat vertex ids ``[V]``."""
        check_tensor("baked density", density, (vertices.shape[0],))
        check_tensor("baked features", features, (vertices.shape[0], self.cfg.feature_dim))
        device = self.index.device
        self.index.copy_(grid.vertex_rows(vertices, self.res, device))
        empty_f = features.new_zeros(1, features.shape[1])
        self.density_table = nn.Parameter(torch.cat([density.new_full((1,), EMPTY_DENSITY),
                                                     density]).to(device))
        self.feature_table = nn.Parameter(torch.cat([empty_f, features]).to(device))

    def keep_cells(self, cells: torch.Tensor) -> None:
        """Keep the rows of only these flat cell ids' vertices, of the cells whose 8 corners
        are all stored: after the bake's pruning, the vertices no occupied cell can reach any
        more are dropped, so the tables a marcher gathers from shrink to what it reads. The
        stored vertices stay exactly the corners of a set of cells (what the web package's
        cell mask encodes)."""
        cells = cells.to(self.index.device)
        whole = (self.index[grid.cell_corners(cells, self.res)] > 0).all(1)
        vertices = grid.cell_vertices(cells[whole], self.res)
        rows = self.index[vertices].long()
        with torch.no_grad():
            self.set_tables(vertices, self.density_table[rows], self.feature_table[rows])

    def after_optimizer_step(self) -> None:
        """Keep row 0 empty after an optimiser step (it stands for all unstored space)."""
        with torch.no_grad():
            self.density_table[0] = EMPTY_DENSITY
            self.feature_table[0] = 0.0

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name, table in (("density_table", self.density_table),
                            ("feature_table", self.feature_table)):  # the size is the bake's
            saved = state_dict.get(prefix + name)
            if saved is not None and saved.shape != table.shape:
                setattr(self, name, nn.Parameter(torch.empty_like(saved)))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def sparse_grid(self) -> SparseGrid:
        return SparseGrid(self.aabb, self.res, self.index, self.density_table.detach(),
                          self.feature_table.detach(), self.cfg.density_activation)

    # -- lookups
    def _corners(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        check_tensor("baked field x", x, (None, 3))
        return grid.trilinear_corners(x, self.aabb, self.res, self.index)

    def _density(self, rows: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return ACTIVATIONS[self.cfg.density_activation]((self.density_table[rows] * w).sum(dim=1))

    def lookup(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """``(sigma [N], features [N, F])`` at canonical points."""
        rows, w = self._corners(x)
        features = torch.bmm(w[:, None, :], self.feature_table[rows]).squeeze(1)
        return self._density(rows, w), features

    def density(self, x: torch.Tensor, code: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self._density(*self._corners(x))

    def shade(self, features: torch.Tensor, dirs: torch.Tensor,
              code: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Colour ``[R, 3]`` from (composited, opacity-normalised) features and view dirs."""
        return self.color_head(features, dirs, code)

    def forward(self, x: torch.Tensor, dirs: torch.Tensor,
                code: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Per-sample colour (the Field contract; e.g. an ONNX export); the graph's deferred
        path shades per ray."""
        sigma, features = self.lookup(x)
        return sigma, self.shade(features, dirs, code)
