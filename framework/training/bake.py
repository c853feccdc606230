"""Baking: a trained canonical field as a sparse grid with deferred shading (SNeRG-style).

Why: at inference the hash encoding + MLP per sample dominates a CPU frame. Baking stores, only
for the occupied cells of a grid over the scene box, per-vertex raw density and a small feature
vector (initialised from the trained field's geometry features); a point's values are the
trilinear blend of its cell's 8 vertices. Colour is not evaluated per sample: the features are
composited along the ray like colour would be, divided by the opacity, and a tiny MLP (a copy of
the trained colour head, same view-direction and code inputs) runs **once per ray** on them.

Storage: ``index [(R+1)^3]`` int32 maps a lattice vertex to its row in the value tables, or to
row 0 -- the empty row (raw density ``EMPTY_DENSITY``, zero features) shared by every vertex
outside occupied space. Only vertices of occupied cells get rows.

Which cells: the occupancy grid lives in observed space; the baked grid in canonical space. The
occupied cells' points (several jittered points per cell) are warped by the deformer under the
training codes, the bake cells they land in are marked, then dilated by ``dilation`` cells.

A bake is a checkpoint (``framework/core/checkpoint.py`` format) whose field slot is ``baked``, so
``render/evaluate/stream/bench`` load it exactly like the trained checkpoint. ``bake_version``
in the field config is checked when it is built: a file of another layout fails naming both.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from framework.core.contracts import Encoder, Field, check_tensor
from framework.core.errors import ConfigError, InputError
from framework.core.registry import ComponentConfig, build, register

#: layout of the baked tables; bump when it changes.
BAKE_VERSION = 1
#: raw density of the empty row: trunc_exp(-30) ~ 1e-13, transparent at any step.
EMPTY_DENSITY = -30.0
_CORNERS = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def cell_vertices(cells: torch.Tensor, res: int) -> torch.Tensor:
    """Flat ids (sorted, unique) of the 8 corner vertices of flat cell ids ``cells`` of a
    ``res^3`` grid, on its ``(res+1)^3`` vertex lattice."""
    r, n = res, res + 1
    ijk = torch.stack([cells // r ** 2, (cells // r) % r, cells % r], 1)
    corners = (ijk[:, None, :] + _CORNERS.to(ijk.device)).reshape(-1, 3)
    return torch.unique((corners[:, 0] * n + corners[:, 1]) * n + corners[:, 2])


def lattice_points(vertices: torch.Tensor, aabb: torch.Tensor, res: int) -> torch.Tensor:
    """World points ``[N, 3]`` of flat vertex ids of the ``(res+1)^3`` lattice over ``aabb``."""
    n = res + 1
    ijk = torch.stack([vertices // n ** 2, (vertices // n) % n, vertices % n], 1)
    lo, hi = aabb[:3], aabb[3:]
    return lo + ijk.to(lo.dtype) / res * (hi - lo)


def vertex_rows(vertices: torch.Tensor, res: int, device=None) -> torch.Tensor:
    """``index [(res+1)^3]`` int32: vertex ``vertices[i]`` -> table row ``i + 1``, others 0."""
    index = torch.zeros((res + 1) ** 3, dtype=torch.int32, device=device)
    index[vertices.to(index.device)] = torch.arange(1, len(vertices) + 1, dtype=torch.int32,
                                                    device=index.device)
    return index


def trilinear_corners(x: torch.Tensor, aabb: torch.Tensor, res: int, index: torch.Tensor
                      ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Table rows ``[N, 8]`` (via ``index``) of each point's cell vertices and the trilinear
    weights ``[N, 8]``; points outside ``aabb`` are clamped onto it."""
    lo, hi = aabb[:3].to(x), aabb[3:].to(x)
    u = ((x - lo) / (hi - lo) * res).clamp(0, res)
    cell = u.floor().clamp(max=res - 1)
    f = u - cell
    corners = _CORNERS.to(x.device)
    ijk = cell.long()[:, None, :] + corners  # [N, 8, 3]
    n = res + 1
    rows = index[(ijk[..., 0] * n + ijk[..., 1]) * n + ijk[..., 2]].long()
    w = torch.where(corners.bool(), f[:, None, :], 1 - f[:, None, :]).prod(dim=2)
    return rows, w



@register("field", "baked")
class BakedField(Field):
    """Sparse baked grid (density + features, trilinear) with a per-ray view-dependent MLP."""

    #: the graph composites ``lookup`` features and calls ``shade`` once per ray.
    deferred = True

    @dataclass
    class Config(ComponentConfig):
        #: bake cells along each side of the scene box.
        resolution: int = 128
        feature_dim: int = 15
        color_hidden_dim: int = 64
        color_num_layers: int = 2
        color_code: bool = True
        dir_encoder: Any = None
        code_encoder: Any = None
        #: layout version of the stored tables (checked against BAKE_VERSION).
        bake_version: int = BAKE_VERSION

        def __post_init__(self):
            if self.bake_version != BAKE_VERSION:
                raise ConfigError(f"field.bake_version={self.bake_version}: this bake file has "
                                  f"another layout; this Roundtable reads version {BAKE_VERSION} "
                                  "(bake the checkpoint again with task=bake)")
            for key in ("resolution", "color_hidden_dim"):
                if getattr(self, key) < 1:
                    raise ConfigError(f"field.{key} must be >= 1, got {getattr(self, key)}")
            for key in ("feature_dim", "color_num_layers"):
                if getattr(self, key) < 0:
                    raise ConfigError(f"field.{key} must be >= 0, got {getattr(self, key)}")

    def __init__(self, cfg: Config, aabb, code_dim: int = 0, pos_encoder: Optional[Encoder] = None):
        from framework.geometry.aabb import check_aabb
        from plugins.fields.nerf import mlp

        super().__init__()
        del pos_encoder  # the grid replaces the position encoding
        self.cfg, self.code_dim, self.res = cfg, code_dim, cfg.resolution
        self.register_buffer("aabb", check_aabb(aabb).float(), persistent=False)
        self.dir_encoder = (build("encoder", cfg.dir_encoder, where="field.dir_encoder", in_dim=3)
                            if cfg.dir_encoder is not None else None)
        self.color_code = cfg.color_code and code_dim > 0
        self.code_encoder = (build("encoder", cfg.code_encoder, where="field.code_encoder",
                                   in_dim=code_dim)
                             if self.color_code and cfg.code_encoder is not None else None)
        code_out = self.code_encoder.out_dim if self.code_encoder is not None else code_dim
        dir_out = self.dir_encoder.out_dim if self.dir_encoder is not None else 0
        self.color_net = mlp(cfg.feature_dim + dir_out + code_out * self.color_code,
                             cfg.color_hidden_dim, cfg.color_num_layers, 3)
        self.register_buffer("index", torch.zeros((cfg.resolution + 1) ** 3, dtype=torch.int32))
        self.density_table = nn.Parameter(torch.full((1,), EMPTY_DENSITY))
        self.feature_table = nn.Parameter(torch.zeros(1, cfg.feature_dim))

    # -- storage
    @property
    def stored_vertices(self) -> int:
        return self.density_table.shape[0] - 1

    def vertex_points(self, vertices: torch.Tensor) -> torch.Tensor:
        """World points ``[N, 3]`` of flat lattice vertex ids."""
        return lattice_points(vertices, self.aabb, self.res)

    def set_tables(self, vertices: torch.Tensor, density: torch.Tensor,
                   features: torch.Tensor) -> None:
        """Store raw density ``[V]`` and features ``[V, F]`` for flat vertex ids ``[V]``."""
        check_tensor("baked density", density, (vertices.shape[0],))
        check_tensor("baked features", features, (vertices.shape[0], self.cfg.feature_dim))
        device = self.index.device
        self.index.copy_(vertex_rows(vertices, self.res, device))
        empty_f = features.new_zeros(1, features.shape[1])
        self.density_table = nn.Parameter(torch.cat([density.new_full((1,), EMPTY_DENSITY),
                                                     density]).to(device))
        self.feature_table = nn.Parameter(torch.cat([empty_f, features]).to(device))

    def reset_empty_row(self) -> None:
        """Keep row 0 empty after an optimiser step (it stands for all unstored space)."""
        with torch.no_grad():
            self.density_table[0] = EMPTY_DENSITY
            self.feature_table[0] = 0.0

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("density_table", "feature_table"):  # the table size is the bake's
            saved = state_dict.get(prefix + name)
            if saved is not None and saved.shape != getattr(self, name).shape:
                setattr(self, name, nn.Parameter(torch.empty_like(saved)))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # -- lookups
    def _corners(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        check_tensor("baked field x", x, (None, 3))
        return trilinear_corners(x, self.aabb, self.res, self.index)

    def _density(self, rows: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        from plugins.fields.nerf import trunc_exp

        return trunc_exp((self.density_table[rows] * w).sum(dim=1))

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
        check_tensor("baked field dirs", dirs, (features.shape[0], 3))
        parts = [features]
        if self.dir_encoder is not None:
            parts.append(self.dir_encoder(dirs))
        if self.color_code:
            if code is None:
                raise InputError(f"baked field needs an expression code [R, {self.code_dim}]")
            code = code.expand(features.shape[0], -1) if code.ndim == 1 else code
            check_tensor("baked field code", code, (features.shape[0], self.code_dim))
            parts.append(self.code_encoder(code) if self.code_encoder is not None else code)
        return torch.sigmoid(self.color_net(torch.cat(parts, dim=1)))

    def forward(self, x: torch.Tensor, dirs: torch.Tensor,
                code: Optional[torch.Tensor] = None) -> Tuple[torch.Tensor, torch.Tensor]:
        """Per-sample colour (the Field contract); the graph's deferred path shades per ray."""
        sigma, features = self.lookup(x)
        return sigma, self.shade(features, dirs, code)


# ------------------------------------------------------------------------------ baking

@dataclass
class BakeReport:
    cells: int
    vertices: int
    seconds: float
    loss_start: float
    loss_end: float


def bake_cells(graph, resolution: int, codes: torch.Tensor, dilation: int,
               points_per_cell: int = 4, seed: int = 0) -> torch.Tensor:
    """Occupied bake cells ``[res^3]`` (bool) in canonical space: the occupancy grid's cells,
    warped by the deformer under ``codes [K, C]``, dilated by ``dilation`` cells."""
    sampler = graph.sampler
    if not hasattr(sampler, "occupied"):
        raise ConfigError("task=bake needs an occupancy sampler (its grid says where the head is)")
    index = torch.nonzero(sampler.occupied).squeeze(1)
    if len(index) == 0:
        raise InputError("the checkpoint's occupancy grid is empty: nothing to bake")
    torch.manual_seed(seed)
    pts = sampler.cell_points(index.repeat(points_per_cell), jitter=True)
    lo, hi = graph.aabb[:3], graph.aabb[3:]
    occupied = torch.zeros(resolution ** 3, dtype=torch.bool, device=pts.device)
    with torch.no_grad():
        for code in (codes if not graph.deformer.rigid else codes[:1]):
            canon = pts
            if not graph.deformer.rigid:
                canon, _ = graph.deformer(pts, code.reshape(1, -1).expand(len(pts), -1))
            ijk = ((canon - lo) / (hi - lo) * resolution).floor().long().clamp(0, resolution - 1)
            occupied[(ijk[:, 0] * resolution + ijk[:, 1]) * resolution + ijk[:, 2]] = True
    grid = occupied.reshape(1, 1, *(resolution,) * 3).float()
    if dilation:
        grid = F.max_pool3d(grid, 2 * dilation + 1, stride=1, padding=dilation)
    return grid.reshape(-1) > 0


def baked_config(teacher_cfg: Dict[str, Any], resolution: int) -> Dict[str, Any]:
    """The ``field`` slot of a bake of a trained ``nerf`` field (its saved config)."""
    if teacher_cfg.get("name") != "nerf":
        raise ConfigError(f"task=bake bakes a 'nerf' field; this checkpoint's field is "
                          f"'{teacher_cfg.get('name')}'")
    if teacher_cfg.get("density_code"):
        raise ConfigError("task=bake: a field whose density depends on the expression code "
                          "(field.density_code=true) cannot be baked into one grid")
    return {"name": "baked", "resolution": resolution, "feature_dim": teacher_cfg["geo_feat_dim"],
            "color_hidden_dim": teacher_cfg["color_hidden_dim"],
            "color_num_layers": teacher_cfg["color_num_layers"],
            "color_code": teacher_cfg["color_code"], "dir_encoder": teacher_cfg["dir_encoder"],
            "code_encoder": teacher_cfg["code_encoder"], "bake_version": BAKE_VERSION}


@torch.no_grad()
def _teacher_tables(teacher, points: torch.Tensor, chunk: int = 65536):
    """Raw density ``[V]`` and geometry features ``[V, F]`` of the trained field at points."""
    from framework.geometry.aabb import normalize

    dens, feats = [], []
    for x in points.split(chunk):
        raw = teacher.density_net(teacher.pos_encoder(
            normalize(x, teacher.aabb, teacher.pos_encoder.domain)))
        dens.append(raw[:, 0])
        feats.append(raw[:, 1:])
    return torch.cat(dens), torch.cat(feats)


def _cell_centres(cells: torch.Tensor, aabb: torch.Tensor, res: int) -> torch.Tensor:
    ijk = torch.stack([cells // res ** 2, (cells // res) % res, cells % res], 1)
    return aabb[:3] + (ijk.to(aabb.dtype) + 0.5) / res * (aabb[3:] - aabb[:3])


def _step(graph, resolution: int) -> float:
    """The marching step the baked grid will be sampled at (the sampler's, else a cell)."""
    step = getattr(graph.sampler, "step_size", None)
    return float(step) if step else float((graph.aabb[3:] - graph.aabb[:3]).min()) / resolution


def bake_graph(graph, teacher_cfg: Dict[str, Any], codes: torch.Tensor, resolution: int,
               dilation: int = 1, min_thickness: float = 0.0) -> Tuple[BakedField, int]:
    """A :class:`BakedField` sampled from ``graph``'s trained field (config ``teacher_cfg``)
    over its occupied space, and the number of occupied bake cells. ``min_thickness > 0``
    keeps only cells where some vertex's optical thickness per marching step reaches it
    (plus one ring of cells around them)."""
    cfg = baked_config(teacher_cfg, resolution)
    baked = build("field", cfg, where="field", aabb=graph.aabb, code_dim=graph.code_dim)
    baked.to(graph.aabb.device)
    occupied = bake_cells(graph, resolution, codes, dilation)
    cells = torch.nonzero(occupied).squeeze(1)
    vertices = cell_vertices(cells, resolution)
    density, features = _teacher_tables(graph.field, baked.vertex_points(vertices))
    if min_thickness > 0:  # drop cells the trained density leaves empty, keep a ring around
        rows = vertex_rows(vertices, resolution, density.device)
        corner_rows, _ = trilinear_corners(_cell_centres(cells, graph.aabb, resolution),
                                           graph.aabb, resolution, rows)
        sigma = torch.exp(torch.cat([density.new_full((1,), EMPTY_DENSITY), density]).clamp(
            max=15))
        dense = sigma[corner_rows].amax(1) * _step(graph, resolution) >= min_thickness
        keep = torch.zeros_like(occupied)
        keep[cells[dense]] = True
        grown = F.max_pool3d(keep.reshape(1, 1, *(resolution,) * 3).float(), 3, stride=1,
                             padding=1).reshape(-1) > 0
        cells = torch.nonzero(grown & occupied).squeeze(1)
        kept = cell_vertices(cells, resolution)
        pick = rows[kept].long() - 1
        vertices, density, features = kept, density[pick], features[pick]
    baked.set_tables(vertices, density, features)
    baked.color_net.load_state_dict(graph.field.color_net.state_dict())
    for name in ("dir_encoder", "code_encoder"):
        if getattr(baked, name) is not None:
            getattr(baked, name).load_state_dict(getattr(graph.field, name).state_dict())
    return baked, len(cells)


def distil(graph, batcher, background: torch.Tensor, steps: int, batch_rays: int, lr: float,
           mask_weight: float) -> Tuple[float, float]:
    """Fine-tune the baked tables and shading MLP on the training images (deformer and sampler
    frozen). Returns the photometric loss over the first and the last 10 steps."""
    field = graph.field
    for p in graph.parameters():
        p.requires_grad_(False)
    params = [field.density_table, field.feature_table, *field.color_net.parameters()]
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.Adam([{"params": params[:2], "lr": lr},
                            {"params": params[2:], "lr": lr * 0.1}], betas=(0.9, 0.99), eps=1e-15)
    from tqdm import tqdm

    losses = []
    for _ in tqdm(range(steps), desc="bake", unit="step", dynamic_ncols=True):
        rays, codes, target, mask = batcher.sample(batch_rays)
        out = graph.render_rays(rays, codes, training=True, background=background)
        photometric = F.mse_loss(out["rgb"], target)
        loss = photometric + mask_weight * F.mse_loss(out["opacity"], mask)
        if not torch.isfinite(loss):
            raise InputError(f"bake distillation diverged (loss {loss.item()}); lower bake.lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        field.reset_empty_row()
        losses.append(photometric.item())
    for p in graph.parameters():
        p.requires_grad_(False)
    head, tail = losses[:10] or [float("nan")], losses[-10:] or [float("nan")]
    return sum(head) / len(head), sum(tail) / len(tail)


def bake_checkpoint(checkpoint_path: "str | Path", output: "str | Path", resolution: int = 128,
                    dilation: int = 1, steps: int = 200, batch_rays: int = 2048,
                    lr: float = 1e-2, mask_weight: float = 0.1, occupancy_codes: int = 8,
                    min_thickness: float = 1e-3, frames_per_batch: int = 4,
                    seed: int = 0, device: str = "cpu") -> BakeReport:
    """Bake a trained checkpoint into ``output`` (a checkpoint whose field is ``baked``)."""
    from framework.core import checkpoint
    from framework.inference.avatar import load_avatar
    from framework.training.trainer import RayBatcher, farthest_codes, load_dataset

    start = time.perf_counter()
    torch.manual_seed(seed)
    saved = checkpoint.load(checkpoint_path)
    avatar = load_avatar(checkpoint_path, device)
    graph = avatar.graph
    dataset = load_dataset(avatar.dataset)
    train = dataset.tensors("train", device=device)
    codes = avatar.normalise(train["expressions"])
    graph.field, cells = bake_graph(graph, saved["model_config"]["field"],
                                    farthest_codes(codes, occupancy_codes), resolution, dilation,
                                    min_thickness)
    loss0 = loss1 = float("nan")
    if steps:
        batcher = RayBatcher(train, codes, graph.aabb, avatar.background,
                             foreground_fraction=0.75, frames_per_batch=frames_per_batch,
                             seed=seed)
        loss0, loss1 = distil(graph, batcher, avatar.background, steps, batch_rays, lr,
                              mask_weight)
    model_config = {**saved["model_config"], "field": asdict(graph.field.cfg)}
    keep = ("aabb", "code_dim", "expression_mean", "expression_std", "background", "dataset",
            "face_model", "step")
    checkpoint.save(output, {**{k: saved[k] for k in keep if k in saved},
                             "model": graph.state_dict(), "model_config": model_config,
                             "baked_from": str(checkpoint_path)})
    return BakeReport(cells=cells, vertices=graph.field.stored_vertices,
                      seconds=time.perf_counter() - start, loss_start=loss0, loss_end=loss1)

