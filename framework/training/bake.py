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
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from omegaconf import OmegaConf
from tqdm import tqdm

from framework.core import checkpoint, registry
from framework.core.config import BakeConfig, InferenceConfig
from framework.core.contracts import DeferredField, Rays, SplitField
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
               min_thickness: float = 0.0, *, target: str) -> Tuple[object, int]:
    """The baked field of ``graph``'s trained field over its occupied space (built by the
    ``target`` field plugin's ``create_from`` hook, ``bake.field``), and the number of
    occupied bake cells."""
    if not isinstance(graph.field, SplitField):
        raise ConfigError(f"task=bake bakes a field with a geometry/colour split (e.g. nerf); "
                          f"this checkpoint's field is {type(graph.field).__name__}")
    occupied = bake_cells(graph, resolution, codes, dilation)
    cells = torch.nonzero(occupied).squeeze(1)
    if min_thickness > 0:
        cells = _thick_cells(graph, cells, occupied, resolution, min_thickness)
    baked_cls = registry.get("field", target).cls
    if not issubclass(baked_cls, DeferredField):
        raise ConfigError(f"bake.field={target}: a bake writes a deferred-shading field (a "
                          f"grid filled from the trained one), not a {baked_cls.__name__}")
    baked = baked_cls.create_from(graph.field, graph.aabb, graph.code_dim, resolution,
                                  grid.cell_vertices(cells, resolution))
    return baked, len(cells)


@torch.no_grad()
def seen_cells(graph, dataset, codes: torch.Tensor, compositor: Compositor, frames: int,
               warp_grid_res: Optional[int], chunk: int = 16384) -> torch.Tensor:
    """The largest weight ``[res^3]`` any pixel of ``frames`` training frames (evenly
    spaced: a clip's neighbouring frames see the same cells; 0: all), from their own cameras,
    gives a sample in each occupancy cell, rendered as inference renders (each frame's code
    and warp grid on the ``warp_grid_res`` lattice, ``inference.warp_grid_res``; early
    termination): what a cell can contribute to an image the avatar was fitted to.

    Why: a cell whose samples never weigh more than a fraction of a grey level in any
    training pixel is haze or an unseen floater; rays still have to step through it (the
    samples per pixel the fused marcher pays).
    """
    data = dataset.tensors("train", device=graph.aabb.device)
    height, width = dataset.image_size
    return _max_weights(graph, codes, evenly_spaced(len(data["images"]), frames),
                        lambda i: [(data["intrinsics"][i], data["cameras"][i], height, width)],
                        compositor, warp_grid_res, chunk)


@torch.no_grad()
def seat_cells(graph, dataset, codes: torch.Tensor, compositor: Compositor, frames: int,
               warp_grid_res: Optional[int], seats: Sequence[Tuple],
               chunk: int = 16384) -> torch.Tensor:
    """:func:`seen_cells` from every seat camera ``(K, camera_to_head, size)`` of ``seats``
    (the table's), at the codes of ``frames`` training frames.

    Why: the seats are what the other participants see. A cheek the webcam saw edge-on
    weighs little in the training frames but is the face at a 60-degree seat: pruning by the
    training frames alone left holes there (issue 33).
    """
    views = [(torch.as_tensor(K, dtype=torch.float32, device=graph.aabb.device),
              torch.as_tensor(c2h, dtype=torch.float32, device=graph.aabb.device), size, size)
             for K, c2h, size in seats]
    return _max_weights(graph, codes, evenly_spaced(len(codes), frames), lambda i: views,
                        compositor, warp_grid_res, chunk)


def _max_weights(graph, codes, frames, views_of, compositor, warp_grid_res, chunk):
    """Per occupancy cell, the largest weight of its samples over the views ``views_of(i)``
    ``(K, camera_to_head, H, W)`` of each frame ``i`` at its code."""
    occupancy = graph.occupancy_grid()
    lattice = None if graph.deformer.rigid else WarpLattice.of(occupancy, warp_grid_res)
    seen = torch.zeros(occupancy.res ** 3, device=occupancy.aabb.device)
    for i in tqdm(frames, desc="bake: visibility", unit="frame", dynamic_ncols=True):
        frame = graph.prepare(codes[i] if graph.code_dim else None, lattice)
        for K, c2h, h, w in views_of(i):
            _weigh(graph, frame, pixel_rays(K, c2h, h, w, aabb=graph.aabb), compositor, seen,
                   chunk)
    return seen


def evenly_spaced(count: int, frames: int) -> list:
    """``frames`` of ``count`` indices, evenly spaced (0, or ``count`` or more: all)."""
    if not frames or frames >= count:
        return list(range(count))
    return torch.linspace(0, count - 1, frames).round().long().tolist()


def _weigh(graph, frame, rays: Rays, compositor: Compositor, seen: torch.Tensor,
           chunk: int) -> None:
    """Raise ``seen`` to the largest weight each cell's samples get on ``rays``."""
    occupancy = graph.occupancy_grid()
    background = torch.zeros(3, device=seen.device)
    for start in range(0, len(rays), chunk):
        sl = slice(start, start + chunk)
        part = Rays(rays.origins[sl], rays.directions[sl], rays.near[sl], rays.far[sl])
        out = graph.render_rays(part, frame.codes(len(part)), training=False,
                                background=background, frame=frame, compositor=compositor)
        ids = out["sample_ray"]
        t = 0.5 * (out["sample_t_start"] + out["sample_t_end"])
        x = part.origins[ids] + part.directions[ids] * t[:, None]
        seen.scatter_reduce_(0, grid.cell_of(x, occupancy.aabb, occupancy.res),
                             out["weights"], "amax")


def distil(trainer: Trainer, steps: int) -> Tuple[float, float]:
    """Fine-tune through the trainer; the photometric loss over the first and last 10 steps."""
    losses = [trainer.train_step()["photometric"]
              for _ in tqdm(range(steps), desc="bake", unit="step", dynamic_ncols=True)]
    trainer.graph.requires_grad_(False)
    head, tail = losses[:10] or [float("nan")], losses[-10:] or [float("nan")]
    return sum(head) / len(head), sum(tail) / len(tail)


def bake_checkpoint(checkpoint_path: "str | Path", output: "str | Path", opts: BakeConfig,
                    inference: InferenceConfig, seats: Sequence[Tuple] = (), seed: int = 0,
                    device: str = "cpu") -> BakeReport:
    """Bake a trained checkpoint into ``output`` (a checkpoint whose field is ``baked``) with
    the ``bake.*`` options ``opts``; the visibility pass renders as ``inference.*`` renders
    and from ``seats`` (``(K, camera_to_head, size)`` each: the table's seat cameras)."""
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
    train = replace(opts.distil, background=avatar.background.tolist())
    bank = farthest_codes(codes, train.occupancy_codes)
    graph.field, cells = bake_graph(graph, bank, opts.resolution, opts.dilation,
                                    opts.min_thickness, target=opts.field)
    loss0 = loss1 = float("nan")
    if train.steps:
        field = graph.field
        # the tables learn at lr, the shared colour head (already trained) at a tenth of it
        groups = [{"params": [field.density_table, field.feature_table], "lr": train.lr},
                  {"params": list(field.color_head.parameters()), "lr": train.lr * 0.1}]
        cfg = OmegaConf.create({**saved["model_config"], "seed": seed})
        trainer = Trainer(cfg, dataset, Path(output).parent, device, opts=train, graph=graph,
                          param_groups=groups)
        loss0, loss1 = distil(trainer, train.steps)
    occupancy = graph.occupancy_grid()
    before = int(occupancy.occupied.sum())
    if opts.prune_weight > 0:
        compositor = COMPOSITORS[train.kernels]
        keep = seen_cells(graph, dataset, codes, compositor, opts.prune_frames,
                          inference.warp_grid_res) >= opts.prune_weight
        if seats and opts.prune_seat_frames:
            keep |= seat_cells(graph, dataset, codes, compositor, opts.prune_seat_frames,
                               inference.warp_grid_res, seats) >= opts.prune_seat_weight
        occupancy.set_occupied(occupancy.occupied & keep)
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
