"""Baking: a trained checkpoint -> a checkpoint whose field is the sparse baked grid
(``plugins/fields/baked.py``, deferred shading), distilled on the training images.

Which cells: the occupancy grid lives in observed space; the baked grid in canonical space. The
occupied cells' points (several jittered points per cell) are warped by the deformer under the
training codes, the bake cells they land in are marked, then dilated by ``dilation`` cells;
``min_thickness`` then drops cells the trained density leaves empty. The baked field is made by
its ``create_from(teacher)`` hook (the teacher's raw geometry at the kept vertices, its colour
head shared) and fine-tuned through the :class:`~framework.training.trainer.Trainer` with only
the tables and the head trainable.

A bake is a checkpoint (``framework/core/checkpoint.py`` format), so ``render/evaluate/stream/
bench`` load it exactly like the trained one.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional, Tuple

import torch
import torch.nn.functional as F
from omegaconf import OmegaConf
from tqdm import tqdm

from framework.core import checkpoint, registry
from framework.core.config import BakeConfig, InferenceConfig, TrainConfig
from framework.core.contracts import Rays, SplitField
from framework.core.errors import ConfigError, InputError
from framework.geometry import grid
from framework.geometry.cameras import pixel_rays
from framework.geometry.warp_lattice import WarpLattice
from framework.rendering.avatar import avatar_from
from framework.rendering.compositing import COMPOSITORS, Compositor
from framework.training.trainer import Trainer, farthest_codes


@dataclass
class BakeReport:
    cells: int
    vertices: int
    #: occupancy cells before and after ``prune_weight``'s pruning (equal without it)
    occupied_before: int
    occupied_after: int
    seconds: float
    loss_start: float
    loss_end: float


def bake_cells(graph, resolution: int, codes: torch.Tensor, dilation: int,
               points_per_cell: int = 4, seed: int = 0) -> torch.Tensor:
    """Occupied bake cells ``[res^3]`` (bool) in canonical space: the occupancy grid's cells,
    warped by the deformer under ``codes [K, C]``, dilated by ``dilation`` cells."""
    occupancy = graph.occupancy_grid()
    if occupancy is None:
        raise ConfigError("task=bake needs an occupancy sampler (its grid says where the head is)")
    index = torch.nonzero(occupancy.occupied).squeeze(1)
    if len(index) == 0:
        raise InputError("the checkpoint's occupancy grid is empty: nothing to bake")
    torch.manual_seed(seed)
    pts = grid.cell_points(index.repeat(points_per_cell), occupancy.aabb, occupancy.res,
                           jitter=True)
    occupied = torch.zeros(resolution ** 3, dtype=torch.bool, device=pts.device)
    with torch.no_grad():
        for code in (codes if not graph.deformer.rigid else codes[:1]):
            canon = pts
            if not graph.deformer.rigid:
                canon, _ = graph.deformer(pts, code.reshape(1, -1).expand(len(pts), -1))
            occupied[grid.cell_of(canon, graph.aabb, resolution)] = True
    cells = occupied.reshape(1, 1, *(resolution,) * 3).float()
    if dilation:
        cells = F.max_pool3d(cells, 2 * dilation + 1, stride=1, padding=dilation)
    return cells.reshape(-1) > 0


def _thick_cells(graph, cells: torch.Tensor, occupied: torch.Tensor, resolution: int,
                 min_thickness: float) -> torch.Tensor:
    """The cells (plus one ring, within ``occupied``) where the trained density's optical
    thickness per marching step reaches ``min_thickness`` at some corner."""
    field = graph.field
    vertices = grid.cell_vertices(cells, resolution)
    rows = grid.vertex_rows(vertices, resolution, cells.device)
    with torch.no_grad():
        sigma = torch.cat([field.density(x) for x in
                           grid.vertex_points(vertices, graph.aabb, resolution).split(65536)])
    sigma = torch.cat([sigma.new_zeros(1), sigma])
    corner_rows, _ = grid.trilinear_corners(grid.cell_points(cells, graph.aabb, resolution),
                                            graph.aabb, resolution, rows)
    dense = sigma[corner_rows].amax(1) * graph.occupancy_grid().step_size >= min_thickness
    keep = torch.zeros_like(occupied)
    keep[cells[dense]] = True
    grown = F.max_pool3d(keep.reshape(1, 1, *(resolution,) * 3).float(), 3, stride=1,
                         padding=1).reshape(-1) > 0
    return torch.nonzero(grown & occupied).squeeze(1)


def bake_graph(graph, codes: torch.Tensor, resolution: int, dilation: int = 1,
               min_thickness: float = 0.0) -> Tuple[object, int]:
    """The baked field of ``graph``'s trained field over its occupied space (built by the
    baked plugin's ``create_from`` hook), and the number of occupied bake cells."""
    if not isinstance(graph.field, SplitField):
        raise ConfigError(f"task=bake bakes a field with a geometry/colour split (e.g. nerf); "
                          f"this checkpoint's field is {type(graph.field).__name__}")
    occupied = bake_cells(graph, resolution, codes, dilation)
    cells = torch.nonzero(occupied).squeeze(1)
    if min_thickness > 0:
        cells = _thick_cells(graph, cells, occupied, resolution, min_thickness)
    baked_cls = registry.get("field", "baked").cls
    baked = baked_cls.create_from(graph.field, graph.aabb, graph.code_dim, resolution,
                                  grid.cell_vertices(cells, resolution))
    return baked, len(cells)


@torch.no_grad()
def seen_cells(graph, dataset, codes: torch.Tensor, compositor: Compositor, frames: int = 0,
               warp_grid_res: Optional[int] = InferenceConfig.warp_grid_res,
               chunk: int = 16384) -> torch.Tensor:
    """The largest weight ``[res^3]`` any training pixel gives a sample in each occupancy
    cell, rendered as inference renders (each frame's code and warp grid, early
    termination): what a cell can contribute to an image the avatar was fitted to.
    ``frames > 0``: that many training frames, evenly spaced (a clip's neighbouring frames
    see the same cells); 0: all.

    Why: a cell whose samples never weigh more than a fraction of a grey level in any
    training pixel is haze or an unseen floater; rays still have to step through it (the
    samples per pixel the fused marcher pays), and from the other seats it is speckle.
    """
    occupancy = graph.occupancy_grid()
    lattice = None if graph.deformer.rigid else WarpLattice.of(occupancy, warp_grid_res)
    data = dataset.tensors("train", device=occupancy.aabb.device)
    height, width = dataset.image_size
    seen = torch.zeros(occupancy.res ** 3, device=occupancy.aabb.device)
    background = torch.zeros(3, device=seen.device)
    count = len(data["images"])
    chosen = range(count) if not frames or frames >= count else \
        torch.linspace(0, count - 1, frames).round().long().tolist()
    for i in tqdm(chosen, desc="bake: visibility", unit="frame", dynamic_ncols=True):
        frame = graph.prepare(codes[i] if graph.code_dim else None, lattice)
        rays = pixel_rays(data["intrinsics"][i], data["cameras"][i], height, width,
                          aabb=graph.aabb)
        for start in range(0, len(rays), chunk):
            sl = slice(start, start + chunk)
            part = Rays(rays.origins[sl], rays.directions[sl], rays.near[sl], rays.far[sl])
            out = graph.render_rays(part, frame.codes(len(part)), training=False,
                                    background=background, frame=frame,
                                    compositor=compositor)
            ids = out["sample_ray"]
            t = 0.5 * (out["sample_t_start"] + out["sample_t_end"])
            x = part.origins[ids] + part.directions[ids] * t[:, None]
            seen.scatter_reduce_(0, grid.cell_of(x, occupancy.aabb, occupancy.res),
                                 out["weights"], "amax")
    return seen


def distil(trainer: Trainer, steps: int) -> Tuple[float, float]:
    """Fine-tune through the trainer; the photometric loss over the first and last 10 steps."""
    losses = [trainer.train_step()["photometric"]
              for _ in tqdm(range(steps), desc="bake", unit="step", dynamic_ncols=True)]
    trainer.graph.requires_grad_(False)
    head, tail = losses[:10] or [float("nan")], losses[-10:] or [float("nan")]
    return sum(head) / len(head), sum(tail) / len(tail)


def bake_checkpoint(checkpoint_path: "str | Path", output: "str | Path",
                    opts: BakeConfig = BakeConfig(), seed: int = 0, device: str = "cpu",
                    occupancy_codes: int = 8) -> BakeReport:
    """Bake a trained checkpoint into ``output`` (a checkpoint whose field is ``baked``) with
    the ``bake.*`` options ``opts``; ``occupancy_codes`` training codes decide the cells."""
    start = time.perf_counter()
    torch.manual_seed(seed)
    saved = checkpoint.load(checkpoint_path)
    avatar = avatar_from(saved, checkpoint_path, device)
    graph = avatar.graph
    if graph.splatted:
        raise ConfigError(f"task=bake: {checkpoint_path} is a Gaussian head (a splat field): it "
                          "is already explicit and renders by rasterising, with nothing to bake")
    dataset = avatar.training_dataset()
    codes = avatar.normalise(dataset.tensors("train", device=device)["expressions"])
    bank = farthest_codes(codes, occupancy_codes)
    graph.field, cells = bake_graph(graph, bank, opts.resolution, opts.dilation,
                                    opts.min_thickness)
    loss0 = loss1 = float("nan")
    if opts.steps:
        field = graph.field
        # the tables learn at lr, the shared colour head (already trained) at a tenth of it
        groups = [{"params": [field.density_table, field.feature_table], "lr": opts.lr},
                  {"params": list(field.color_head.parameters()), "lr": opts.lr * 0.1}]
        train = TrainConfig(steps=opts.steps, batch_rays=opts.batch_rays, lr=opts.lr,
                            lr_final_ratio=1.0, mask_weight=opts.mask_weight,
                            frames_per_batch=opts.frames_per_batch,
                            distortion=opts.distortion, weight_entropy=opts.weight_entropy,
                            background=avatar.background.tolist(), kernels=opts.kernels)
        cfg = OmegaConf.create({**saved["model_config"], "seed": seed})
        trainer = Trainer(cfg, dataset, Path(output).parent, device, opts=train, graph=graph,
                          param_groups=groups)
        loss0, loss1 = distil(trainer, opts.steps)
    occupancy = graph.occupancy_grid()
    before = int(occupancy.occupied.sum())
    if opts.prune_weight > 0:
        seen = seen_cells(graph, dataset, codes, COMPOSITORS[opts.kernels], opts.prune_frames)
        occupancy.set_occupied(occupancy.occupied & (seen >= opts.prune_weight))
        # the baked vertices the remaining cells still reach (as the bake chose its cells)
        reachable = bake_cells(graph, opts.resolution, bank, opts.dilation)
        graph.field.keep_cells(torch.nonzero(reachable).squeeze(1))
    model_config = {**saved["model_config"], "field": asdict(graph.field.cfg)}
    if opts.early_stop_eps is not None:  # the baked avatar's own marching rule, rebuilt on load
        model_config["sampler"] = {**model_config["sampler"], "early_stop_eps": opts.early_stop_eps}
    keep = ("aabb", "code_dim", "expression_mean", "expression_std", "background",
            "face_model", "step")
    checkpoint.save(output, {**{k: saved[k] for k in keep if k in saved},
                             **dataset.reference(Path(output)),
                             "model": graph.state_dict(), "model_config": model_config,
                             "baked_from": str(checkpoint_path)})
    return BakeReport(cells=cells, vertices=graph.field.stored_vertices,
                      occupied_before=before, occupied_after=int(occupancy.occupied.sum()),
                      seconds=time.perf_counter() - start, loss_start=loss0, loss_end=loss1)
