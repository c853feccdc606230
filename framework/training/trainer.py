"""The optimisation loop of the train graph: ray batches -> render -> loss -> Adam.

Rays are drawn mostly from (dilated) foreground pixels, because the head is what we model;
the rest are uniform, so background rays still teach the field to be empty there (mask loss).
Everything random comes from the global torch RNG and one batch generator, both checkpointed,
so ``train.resume=true`` continues exactly where the run stopped.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Dict, List, NamedTuple, Optional

import numpy as np
import torch
import torch.nn.functional as F
from omegaconf import OmegaConf

from framework.core import checkpoint
from framework.core.config import NO_REFINER, InferenceConfig, TrainConfig, device_of
from framework.core import registry
from framework.core.contracts import Encoder, Refiner
from framework.data.dataset import Dataset
from framework.data.face_model import FaceModel
from framework.core.errors import ConfigError, InputError, Interrupted, RoundtableError
from framework.geometry.cameras import pixel_rays, rays_in_box
from framework.rendering.compositing import COMPOSITORS
from framework.rendering.graph import AvatarGraph, graph_bytes, planned_graph
from framework.rendering.renderer import Renderer
from framework.training.distortion import distortion_loss
from framework.training.ray_entropy import weight_entropy_loss
from framework.training.face_prior import (MESH_LAYOUT, SeatDepthRays, SeatDepthViews,
                                           face_depth_loss, face_depth_maps,
                                           face_surface_loss)
from framework.core.images import psnr, write_png
from framework.core.io import require_space, require_writable
from framework.core.memory import require_memory

#: A lower bound of what one training ray holds before any of its samples: origin, direction,
#: bounds, pixel, target, mask, code and outputs with their gradients (64 float32 values).
RAY_BYTES = 64 * 4


class TrainingDiverged(RoundtableError):
    """The loss or the weights became NaN/inf: the run stops, the last good checkpoint stays
    intact."""


def farthest_codes(codes: torch.Tensor, k: int) -> torch.Tensor:
    """``k`` codes spread over the training codes (farthest-point order, starting nearest the
    mean), so the occupancy grid's max over them covers the extremes of the expression range."""
    if len(codes) <= k:
        return codes
    chosen = [int((codes - codes.mean(0)).norm(dim=1).argmin())]
    dist = (codes - codes[chosen[0]]).norm(dim=1)
    for _ in range(k - 1):
        chosen.append(int(dist.argmax()))
        dist = torch.minimum(dist, (codes - codes[chosen[-1]]).norm(dim=1))
    return codes[chosen]


class Batch(NamedTuple):
    """One training batch: rays and, per ray, its code, target colour, mask value, train-split
    frame and pixel."""

    rays: Any
    codes: torch.Tensor
    target: torch.Tensor
    mask: torch.Tensor
    frame: torch.Tensor
    row: torch.Tensor
    col: torch.Tensor


class RayBatcher:
    """Draws training rays with their targets from the train frames of a dataset.

    Each batch comes from ``frames_per_batch`` frames (0: all), so it holds few distinct
    expression codes: a node-based deformer evaluates its node network once per distinct code,
    and a batch over every frame would pay for all of them at every step.
    """

    def __init__(self, data: Dict[str, torch.Tensor], codes: torch.Tensor, aabb: torch.Tensor,
                 background: torch.Tensor, foreground_fraction: float, frames_per_batch: int,
                 seed: int, mirror: float = 0.0):
        self.images, self.masks = data["images"], data["masks"]
        self.cameras, self.intrinsics, self.codes = data["cameras"], data["intrinsics"], codes
        self.aabb, self.background = aabb, background
        self.n_frames, self.height, self.width = self.masks.shape
        self.frames_per_batch = min(frames_per_batch or self.n_frames, self.n_frames)
        grown = F.max_pool2d(self.masks[:, None], kernel_size=7, stride=1, padding=3)[:, 0]
        flat = grown.reshape(self.n_frames, -1) > 0.5
        self.fg_pixels = torch.nonzero(flat)[:, 1]  # foreground pixel ids, grouped by frame
        self.fg_count = flat.sum(dim=1)
        self.fg_offset = torch.cumsum(self.fg_count, 0) - self.fg_count
        self.foreground_fraction = foreground_fraction
        self.mirror = mirror
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self, n: int, refiner: Refiner) -> Batch:
        """``n`` rays; cameras and codes pass through ``refiner`` (differentiably)."""
        g = self.generator
        chosen = torch.randperm(self.n_frames, generator=g)[:self.frames_per_batch]
        frame = chosen[torch.randint(len(chosen), (n,), generator=g)]
        uniform = torch.randint(self.height * self.width, (n,), generator=g)
        u = torch.rand(n, generator=g)
        count = self.fg_count[frame]
        from_fg = (torch.arange(n) < round(n * self.foreground_fraction)) & (count > 0)
        fg_pick = self.fg_offset[frame] + (u * count).long().clamp(max=count.clamp(min=1) - 1)
        pixel = torch.where(from_fg, self.fg_pixels[fg_pick.clamp(max=len(self.fg_pixels) - 1)]
                            if len(self.fg_pixels) else uniform, uniform)
        row, col = pixel // self.width, pixel % self.width
        rays = pixel_rays(self.intrinsics[frame], refiner.cameras(frame, self.cameras[frame]),
                          self.height, self.width, pixels=torch.stack([col, row], dim=1),
                          aabb=self.aabb)
        if self.mirror > 0:
            # the ray seen in a mirror about the head's sagittal plane (x = 0), same colour and
            # code: a near-symmetric face turned one way teaches the other way
            flip = torch.where(torch.rand(n, generator=g) < self.mirror, -1.0, 1.0)
            sign = torch.stack([flip, torch.ones_like(flip), torch.ones_like(flip)], 1)
            rays = rays_in_box(rays.origins * sign.to(rays.origins),
                               rays.directions * sign.to(rays.origins), self.aabb)
        mask = self.masks[frame, row, col]
        target = self.images[frame, row, col] * mask[:, None] + \
            self.background * (1.0 - mask[:, None])
        return Batch(rays, refiner.codes(frame, self.codes[frame]), target, mask, frame, row, col)


class ImageBatcher:
    """Draws whole train frames for a splat field (a rasteriser renders images, not rays):
    each epoch visits every frame once in a random order, as 3DGS does."""

    def __init__(self, n_frames: int, seed: int):
        self.n_frames = n_frames
        self.generator = torch.Generator().manual_seed(seed)
        self.queue: List[int] = []

    def sample(self, n: int) -> torch.Tensor:
        """The next ``n`` frames (train-split indices)."""
        picked = []
        while len(picked) < n:
            if not self.queue:
                self.queue = torch.randperm(self.n_frames, generator=self.generator).tolist()
            picked.append(self.queue.pop())
        return torch.tensor(picked)


class Trainer:
    """Trains an :class:`AvatarGraph` on a dataset; writes checkpoints and previews.

    The one optimisation step of the project (loss, Adam, NaN guard): training builds the
    graph from ``cfg``; a distillation (``task=bake``) passes its ``graph`` and the
    ``param_groups`` to train -- every other parameter is frozen, and so are the sampler's
    occupancy grid and the deformer's nodes, which follow training, not distillation.
    """

    def __init__(self, cfg, dataset: Dataset, output_dir: Path, device: str,
                 opts: Optional[TrainConfig] = None, graph: Optional[AvatarGraph] = None,
                 param_groups: Optional[List[Dict[str, Any]]] = None):
        self.cfg, self.dataset, self.output_dir, self.device = cfg, dataset, output_dir, device
        self.opts: TrainConfig = opts if opts is not None else OmegaConf.to_object(cfg.train)
        self.ckpt_path = checkpoint_path(self.opts, output_dir)
        if not len(dataset.ids("train")):
            raise InputError(f"dataset {dataset.root} has no frame in the train split (every "
                             "frame is 'val'): there is nothing to train on")
        self.face_model = face_model_tensors(dataset)  # everything a save needs, before step one
        torch.manual_seed(cfg.seed)
        self.code_mean = torch.tensor(dataset.expression_mean, dtype=torch.float32)
        self.code_std = torch.tensor(dataset.expression_std, dtype=torch.float32)
        self.aabb = torch.tensor(dataset.scene_aabb, dtype=torch.float32, device=device)
        self.box_diagonal = float((self.aabb[3:] - self.aabb[:3]).norm())
        self.graph = graph if graph is not None else \
            AvatarGraph(cfg, self.aabb, dataset.expression_dim).to(device)
        self.distilling = param_groups is not None
        if self.distilling:
            self.graph.requires_grad_(False)
            for group in param_groups:
                for p in group["params"]:
                    p.requires_grad_(True)
        self.background = torch.tensor(self.opts.background, dtype=torch.float32, device=device)
        #: the compositor ``train.kernels`` names, chosen once here
        self.compositor = COMPOSITORS[self.opts.kernels]
        train = dataset.tensors("train", device=device)
        self.codes = self.normalise(train["expressions"])
        #: a splat field trains on whole frames (its rasteriser and blend are chosen here)
        self.splatting = self.graph.splatted
        if self.splatting:
            from framework.rendering.splatting import splatter

            self.train_frames = train
            self.splatter = splatter(self.opts.kernels)
            self.batcher = ImageBatcher(len(self.codes), cfg.seed)
        else:
            self.batcher = RayBatcher(train, self.codes, self.aabb, self.background,
                                      self.opts.foreground_fraction, self.opts.frames_per_batch,
                                      cfg.seed, 0.0 if self.distilling else self.opts.mirror)
        self.code_bank = farthest_codes(self.codes, self.opts.occupancy_codes)
        #: per-frame corrections (``refiner=``); a distillation refines nothing
        self.refiner_config = {"name": NO_REFINER} if self.distilling or cfg.get("refiner") is None \
            else OmegaConf.to_container(cfg.refiner, resolve=True)
        self.refiner: Refiner = registry.build(
            "refiner", self.refiner_config, where="refiner", frames=len(self.codes),
            code_dim=dataset.expression_dim).to(device)
        #: each train frame's depth to its fitted face surface (framework/training/face_prior.py)
        self.face_depth = None
        prior = self.opts.splat_face_prior if self.splatting else self.opts.face_prior
        if prior > 0 and not self.distilling:
            maps = face_depth_maps(dataset)
            if maps is None:
                print("train: train.face_prior needs a face model on MediaPipe's mesh "
                      f"({MESH_LAYOUT}); this dataset's has none, so the prior is off")
            else:
                self.face_depth = torch.from_numpy(maps).to(device)
        if self.splatting and not self.distilling:  # the splats start from the data
            from framework.training.splat_init import splat_evidence

            self.graph.field.initialise(splat_evidence(
                dataset, train, self.code_mean, self.code_std, self.opts.face_prior_tolerance,
                None if self.face_depth is None else self.face_depth.cpu().numpy()))
        #: the face prior from the other seats (train.face_prior_seats): rays for a ray
        #: field, whole turned views for a splat field
        self.seat_depth = None
        if self.face_depth is not None and self.opts.face_prior_seats:
            self.seat_depth = SeatDepthViews(dataset, self.opts.face_prior_seats, device) \
                if self.splatting else SeatDepthRays(dataset, self.opts.face_prior_seats,
                                                     self.codes, self.aabb, cfg.seed)
        occupancy = self.graph.occupancy_grid()
        if self.opts.carve and not self.distilling and occupancy is not None:
            from framework.geometry.carving import carve

            occupancy.restrict(carve(dataset, occupancy.res).reshape(-1).to(device))
        groups = param_groups or self.graph.param_groups(self.opts.lr)
        sizes = [p.numel() * p.element_size() for g in groups for p in g["params"]]
        # again, now that the model and the data hold their memory: what the first step adds
        require_memory("the model (its encoder/deformer/field/sampler settings)",
                       3 * sum(sizes) + ADAM_TEMPORARIES * max(sizes, default=0),
                       "its gradients, Adam's two moments and its update's temporaries, made "
                       "by the first step", device)
        self.optimizer = torch.optim.Adam(groups + self.refiner.param_groups(self.opts.lr),
                                          lr=self.opts.lr, betas=(0.9, 0.99), eps=1e-15)
        # exponential decay to lr_final_ratio at lr_decay_steps (default: the last step), then
        # constant: a time budget may run more steps than the schedule's horizon
        horizon = self.opts.lr_decay_steps or max(1, self.opts.steps)
        ratio = self.opts.lr_final_ratio
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda step: ratio ** (min(step, horizon) / horizon))
        self.step = 0
        self.first_step = 0  # of this run (after a resume): its inputs are not yet known good
        self.saved_step: Optional[int] = None  # of the checkpoint on disk, once known

    def normalise(self, codes: torch.Tensor) -> torch.Tensor:
        mean, std = self.code_mean.to(codes.device), self.code_std.to(codes.device)
        return (codes - mean) / std

    # -- checkpoints
    def state(self) -> Dict[str, Any]:
        return {"step": self.step, "model": self.graph.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "rng_torch": torch.get_rng_state(), "rng_batch": self.batcher.generator.get_state(),
                "model_config": checkpoint.model_config(self.cfg),
                "refiner": self.refiner.state_dict(), "refiner_config": self.refiner_config,
                "aabb": self.aabb.cpu(), "code_dim": self.dataset.expression_dim,
                "expression_mean": self.code_mean, "expression_std": self.code_std,
                "background": self.background.cpu(), "code_source": self.dataset.code_source,
                **self.dataset.reference(self.ckpt_path), "face_model": self.face_model,
                **({"image_queue": torch.tensor(self.batcher.queue, dtype=torch.long)}
                   if self.splatting else {})}

    def save(self) -> None:
        checkpoint.save(self.ckpt_path, self.state())
        self.saved_step = self.step

    def resume(self) -> None:
        path = self.ckpt_path
        saved = checkpoint.load(path)
        checkpoint.check_same_model(saved["model_config"], self.cfg, path)
        checkpoint.load_state(path, self.graph, saved["model"], "model")
        if saved.get("refiner_config", {"name": NO_REFINER}) != self.refiner_config:
            raise ConfigError(f"{path} was trained with refiner "
                              f"{saved.get('refiner_config')}, not {self.refiner_config}: "
                              "resume with the same refiner= or train anew")
        checkpoint.load_state(path, self.refiner, saved.get("refiner", {}), "refiner")
        checkpoint.load_state(path, self.optimizer, saved.get("optimizer"), "optimizer")
        for group in self.optimizer.param_groups:  # Adam's moments: the shapes of their weights
            for p in group["params"]:
                for name, value in self.optimizer.state.get(p, {}).items():
                    if name != "step" and isinstance(value, torch.Tensor) and \
                            value.shape != p.shape:
                        raise InputError(f"checkpoint {path}: optimizer state {name} is "
                                         f"{list(value.shape)} for a weight of "
                                         f"{list(p.shape)}")
        checkpoint.load_state(path, self.scheduler, saved.get("scheduler"), "scheduler")
        if self.splatting:  # the frames left in this epoch's order
            queue = saved.get("image_queue")
            if not isinstance(queue, torch.Tensor) or queue.ndim != 1 or (len(queue) and (
                    int(queue.min()) < 0 or int(queue.max()) >= self.batcher.n_frames)):
                raise InputError(f"checkpoint {path}: image_queue is missing or not a list of "
                                 f"train frames (0..{self.batcher.n_frames - 1})")
            self.batcher.queue = queue.tolist()
        for key, restore in (("rng_torch", torch.set_rng_state),
                             ("rng_batch", self.batcher.generator.set_state)):
            if key not in saved:
                raise InputError(f"checkpoint {path} holds no {key}: it cannot be resumed")
            try:
                restore(saved[key])
            except (RuntimeError, TypeError, ValueError) as err:
                raise InputError(f"checkpoint {path}: {key} is not an RNG state "
                                 f"({str(err).splitlines()[0][:160]})") from None
        self.step = self.saved_step = saved["step"]

    # -- the loop
    def seat_prior_loss(self, frames: torch.Tensor) -> torch.Tensor:
        """The face-surface prior on ``train.face_prior_seat_rays`` rays from the other seats
        of ``frames`` (the batch's); 0 where their turned views miss the face model."""
        drawn = self.seat_depth.sample(self.opts.face_prior_seat_rays, frames)
        if drawn is None:
            return self.background.new_zeros(())
        rays, codes, depth = drawn
        out = self.graph.render_rays(rays, codes, training=True, background=self.background,
                                     compositor=self.compositor)
        return face_depth_loss(out["weights"], 0.5 * (out["sample_t_start"] +
                                                      out["sample_t_end"]),
                               out["sample_ray"], depth, self.opts.face_prior_tolerance)

    def train_step(self) -> Dict[str, float]:
        graph, opts = self.graph, self.opts
        if not self.distilling:
            if graph.sampler is not None:
                graph.sampler.update(self.step, graph.max_density(self.code_bank))
                graph.after_occupancy_update(self.step)
            for module in graph.modules():
                if isinstance(module, Encoder):
                    module.set_step(self.step)
        loss, stats, views = self.splat_loss() if self.splatting else self.ray_loss()
        if not torch.isfinite(loss):
            self.diverged(f"the loss became {loss.item()}")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        for group in self.optimizer.param_groups:  # a refiner's groups wait for the field
            if self.step < group.get("start_step", 0):
                for p in group["params"]:
                    p.grad = None
        for means2d, visible, size in views:  # a splat field's densification statistics
            graph.field.observe(means2d.grad, visible, size)
        self.optimizer.step()
        graph.field.after_optimizer_step()
        if self.splatting and not self.distilling:
            graph.field.densify(self.step, self.optimizer)
        # a finite loss can still take a step to inf weights (a huge lr): stop before they are
        # checkpointed over the last good ones or rendered into NaN pixels
        if not torch.stack([p.detach().abs().amax() for p in graph.parameters()
                            if p.numel()]).isfinite().all():
            self.diverged("the weights became NaN/inf after the optimiser step")
        self.scheduler.step()
        self.step += 1
        return {"loss": loss.item(), **stats}

    def ray_loss(self):
        """The ray field's loss on one batch of rays: ``(loss, stats, [])``."""
        graph, opts = self.graph, self.opts
        batch = self.batcher.sample(opts.batch_rays, self.refiner)
        try:
            out = graph.render_rays(batch.rays, batch.codes, training=True,
                                    background=self.background, compositor=self.compositor)
        except InputError as err:
            if self.step == self.first_step:  # a real input or config problem
                raise
            # the same inputs rendered fine before this run's first step: the weights now make
            # the field's outputs non-finite (the compositor refuses them)
            self.diverged(f"the field's outputs became invalid ({err})")
        rgb = self.refiner.appearance(batch.frame, out["rgb"], out["opacity"], self.background)
        photometric = F.mse_loss(rgb, batch.target)
        loss = photometric + opts.mask_weight * F.mse_loss(out["opacity"], batch.mask) + \
            out["aux_loss"] + self.refiner.prior_loss().to(photometric)
        if self.face_depth is not None:
            target = self.face_depth[batch.frame, batch.row, batch.col]
            target = torch.where(batch.mask > 0.5, target, torch.full_like(target, float("nan")))
            loss = loss + opts.face_prior * face_depth_loss(
                out["weights"], 0.5 * (out["sample_t_start"] + out["sample_t_end"]),
                out["sample_ray"], target, opts.face_prior_tolerance)
        if self.seat_depth is not None:
            loss = loss + opts.face_prior * self.seat_prior_loss(batch.frame.unique())
        if opts.distortion > 0:
            loss = loss + opts.distortion * distortion_loss(
                out["weights"], out["sample_t_start"], out["sample_t_end"], out["sample_ray"],
                len(batch.target)) / self.box_diagonal
        if opts.weight_entropy > 0:
            loss = loss + opts.weight_entropy * weight_entropy_loss(
                out["weights"], out["sample_ray"], len(batch.target))
        return loss, {"photometric": photometric.item(), "psnr": psnr(photometric.item()),
                      "samples_per_ray": out["samples_per_ray"].mean().item()}, []

    def splat_loss(self):
        """A splat field's loss on ``train.images_per_step`` whole frames (3DGS's ``(1 -
        ssim_weight) L1 + ssim_weight (1 - SSIM)`` on the masked target, the mask loss on the
        opacity, the face-surface prior on the rendered depth, the field's regularisers):
        ``(loss, stats, views)``, ``views`` what densification reads after the backward."""
        from kornia.metrics import ssim

        from framework.rendering.splatting import rasterise

        graph, opts, data = self.graph, self.opts, self.train_frames
        frames = self.batcher.sample(opts.images_per_step).to(self.codes.device)
        cameras = self.refiner.cameras(frames, data["cameras"][frames])
        codes = self.refiner.codes(frames, self.codes[frames])
        height, width = data["masks"].shape[1:]
        loss = self.refiner.prior_loss().to(self.background)
        views, mse, blended = [], 0.0, 0.0
        for i, frame in enumerate(frames):
            splats, aux = graph.splats(codes[i] if codes.shape[1] else None)
            try:
                out = rasterise(splats, data["intrinsics"][frame], cameras[i], height, width,
                                self.background, self.splatter, graph.field.max_splats)
            except InputError as err:
                if self.step == self.first_step:
                    raise
                self.diverged(f"the splats became invalid ({err})")
            out["means2d"].retain_grad()
            views.append((out["means2d"], out["visible"], max(height, width)))
            rgb = self.refiner.appearance(
                frame.expand(height * width), out["rgb"].reshape(-1, 3),
                out["opacity"].reshape(-1), self.background).reshape(height, width, 3)
            mask = data["masks"][frame]
            target = data["images"][frame] * mask[..., None] + \
                self.background * (1 - mask[..., None])
            similarity = ssim(rgb.permute(2, 0, 1)[None], target.permute(2, 0, 1)[None],
                              11).mean()
            loss = loss + (1 - opts.ssim_weight) * (rgb - target).abs().mean() + \
                opts.ssim_weight * (1 - similarity) + \
                opts.mask_weight * F.mse_loss(out["opacity"], mask) + sum(aux.values(), 0.0)
            if self.face_depth is not None:
                on_face = torch.where(mask > 0.5, self.face_depth[frame],
                                      torch.full_like(mask, float("nan")))
                loss = loss + opts.splat_face_prior * face_surface_loss(
                    out["depth"], out["opacity"], on_face, opts.face_prior_tolerance)
            if self.seat_depth is not None:  # one seat's turned view of this frame a step
                seat = int(torch.randint(self.seat_depth.views, ()))
                turned = rasterise(splats, data["intrinsics"][frame],
                                   self.seat_depth.cameras[frame, seat], height, width,
                                   self.background, self.splatter, graph.field.max_splats)
                loss = loss + opts.splat_face_prior * face_surface_loss(
                    turned["depth"], turned["opacity"], self.seat_depth.depth[frame, seat],
                    opts.face_prior_tolerance)
            mse += F.mse_loss(rgb.detach(), target).item() / len(frames)
            blended += out["samples_per_ray"].mean().item() / len(frames)
        loss = loss + sum(graph.field.regularisers().values(), 0.0)
        return loss, {"photometric": mse, "psnr": psnr(mse), "samples_per_ray": blended,
                      "splats": float(len(splats))}, views

    def diverged(self, what: str) -> None:
        raise TrainingDiverged(
            f"training diverged: {what} at step {self.step} "
            f"(lr {self.scheduler.get_last_lr()[0]:.3g}); the last good checkpoint is "
            f"{self.ckpt_path if self.ckpt_path.exists() else '(none written yet)'}; "
            "lower train.lr or check the data")

    def run(self) -> Dict[str, float]:
        from tqdm import tqdm

        opts = self.opts
        if opts.resume:
            self.resume()
        start, begin = self.step, time.perf_counter()
        self.first_step = start
        stats: Dict[str, float] = {}
        history = []
        bar = tqdm(total=opts.steps, initial=start, desc="train", unit="step", dynamic_ncols=True)
        try:
            while self.step < opts.steps:
                if opts.max_seconds and time.perf_counter() - begin > opts.max_seconds:
                    break
                stats = self.train_step()
                history.append(stats["loss"])
                bar.update(1)
                if self.step % opts.log_every == 0 or self.step == opts.steps:
                    rate = (self.step - start) * opts.batch_rays / (time.perf_counter() - begin)
                    bar.set_postfix(loss=f"{stats['loss']:.4f}", psnr=f"{stats['psnr']:.2f}",
                                    spr=f"{stats['samples_per_ray']:.1f}", rays_s=f"{rate:.0f}")
                if self.step % opts.val_every == 0:
                    stats["val_psnr"] = self.preview()
                    self.check_saturation(bar)
                if self.step % opts.checkpoint_every == 0:
                    self.save()
            self.save()
        except KeyboardInterrupt:  # a checkpoint write in progress leaves the previous one whole
            raise Interrupted(f"interrupted at step {self.step}; " + (
                f"last checkpoint at step {self.saved_step}: {self.ckpt_path}"
                if self.saved_step is not None else "no checkpoint written yet")) from None
        finally:
            bar.close()
        seconds = time.perf_counter() - begin
        saturation = self.check_saturation(None)
        return {**self.report_refinement(), "train_steps": self.step, "train_seconds": seconds,
                "train_color_saturation": saturation,
                "train_loss": float(np.mean(history[-20:])) if history else float("nan"),
                "train_psnr": stats.get("psnr", float("nan")),
                "train_samples_per_ray": stats.get("samples_per_ray", float("nan")),
                "parameters": sum(p.numel() for p in self.graph.parameters())}

    def report_refinement(self) -> Dict[str, float]:
        """The refiner's per-frame corrections: ``refinement.png`` (each over the clip) and
        their means as metrics (``refine_<name>_mean``)."""
        summary = {k: v.detach().cpu().numpy() for k, v in self.refiner.summary().items()}
        if not summary:
            return {}
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from framework.core.io import atomic_path

        ids = self.dataset.ids("train")
        fig, axes = plt.subplots(len(summary), 1, figsize=(7, 1.8 * len(summary)), sharex=True,
                                 squeeze=False)
        for ax, (name, values) in zip(axes[:, 0], summary.items()):
            ax.plot(ids, values, ".-", ms=3)
            ax.set_ylabel(name, fontsize=8)
        axes[-1, 0].set_xlabel("frame")
        fig.suptitle(f"per-frame corrections ({self.refiner_config['name']})", fontsize=9)
        fig.tight_layout()
        with atomic_path(self.output_dir / "refinement.png") as tmp:
            fig.savefig(tmp, format="png", dpi=90)
        plt.close(fig)
        return {f"refine_{name}_mean": float(values.mean()) for name, values in summary.items()}

    def check_saturation(self, bar) -> float:
        """The colour head's saturated share (framework/training/saturation.py), warned about
        above its limit; NaN where the field has no colour head to probe (a baked field)."""
        from framework.core.contracts import SplitField
        from framework.training.saturation import color_saturation, saturation_warning

        if self.distilling or not isinstance(self.graph.field, SplitField):
            return float("nan")
        share = color_saturation(self.graph.field, self.aabb, self.code_bank[0]
                                 if self.dataset.expression_dim else None)
        warning = saturation_warning(share, self.step)
        if warning:
            (bar.write if bar is not None else print)(f"train: {warning}")
        return share

    def preview(self) -> float:
        """Render the first held-out frame; write ``preview.png`` (truth | render); its PSNR."""
        val = self.dataset.tensors("val", device=self.device)
        if not len(val["images"]):
            return float("nan")
        code = self.normalise(val["expressions"][0])
        height, width = val["masks"].shape[1:]
        self.graph.eval()
        renderer = Renderer(self.graph, self.background,
                            InferenceConfig(chunk=self.opts.chunk, kernels=self.opts.kernels))
        out = renderer.render_view(val["intrinsics"][0], val["cameras"][0], height, width,
                                   renderer.prepare(code))
        self.graph.train()
        mask = val["masks"][0][..., None]
        truth = val["images"][0] * mask + self.background * (1 - mask)
        value = psnr(F.mse_loss(out["rgb"], truth).item())
        write_png(self.output_dir / "preview.png", torch.cat([truth, out["rgb"]], dim=1))
        return value


def face_model_tensors(dataset: Dataset) -> Dict[str, torch.Tensor]:
    """The dataset's face model as tensors (its numeric arrays), so a checkpoint carries the
    identity and expression basis the live pose estimator needs. Read and validated by
    :meth:`FaceModel.load` when training starts: a damaged file must not wait for the first
    checkpoint save, after all the steps, to fail."""
    if dataset.face_model_path is None:
        return {}
    model = FaceModel.load(dataset.face_model_path)
    return {k: torch.from_numpy(np.array(v)) for k, v in model.arrays().items()}


def checkpoint_path(opts, output_dir: Path) -> Path:
    """Where a run writes its checkpoint: ``train.checkpoint``, or ``<run dir>/checkpoint.pt``."""
    return Path(opts.checkpoint or Path(output_dir) / "checkpoint.pt")


def check_training(cfg, output_dir: Path) -> None:
    """What training refuses before any work: an unwritable or occupied checkpoint location
    (a new run silently replaced a trained checkpoint), a ray batch memory cannot hold."""
    opts = cfg.train
    path = checkpoint_path(opts, output_dir)
    require_writable("train.checkpoint", path.parent)
    if path.exists() and not (opts.resume or opts.overwrite):
        raise ConfigError(f"{path} already holds a checkpoint: continue it with "
                          "train.resume=true, replace it with train.overwrite=true, or train "
                          "into another train.checkpoint / hydra.run.dir")
    require_memory(f"train.batch_rays={opts.batch_rays}", opts.batch_rays * RAY_BYTES,
                   f"{RAY_BYTES} bytes per ray before its samples", device_of(cfg))
    check_model_size(cfg, path)


#: Adam's update makes temporaries the size of the tensor it updates (torch's single-tensor
#: path: the square root of the second moment, then its division), beside the moments: under
#: ``ulimit -v`` a model whose weights, gradients and moments fitted died there (issue 32)
ADAM_TEMPORARIES = 2


def check_model_size(cfg, checkpoint_file: Path) -> None:
    """Refuse a model whose training state memory cannot hold (``encoder.log2_table_size=30``
    trained to 9 GB of RSS and a 4.2 GB checkpoint), or whose checkpoint the disk cannot hold,
    sized on the meta device before the dataset loads: in memory its weights, their gradients
    and Adam's two moments plus its buffers and Adam's temporaries; on disk the weights, the
    moments and the buffers. The trainer checks the first step's share again once the model
    and the dataset are loaded."""
    graph = planned_graph(cfg, torch.tensor([-1.0] * 3 + [1.0] * 3), code_dim=1)
    if graph is None:
        return
    size = graph_bytes(graph)
    require_space("train.checkpoint", checkpoint_file.parent,
                  3 * size["parameters"] + size["buffers"],
                  "its checkpoint (weights, Adam's two moments, buffers)")
    largest = max(graph.named_parameters(), key=lambda item: item[1].numel(), default=None)
    detail = f"; the largest, {largest[0]}, is {list(largest[1].shape)}" if largest else ""
    largest_bytes = largest[1].numel() * largest[1].element_size() if largest else 0
    require_memory("the model (its encoder/deformer/field/sampler settings)",
                   4 * size["parameters"] + size["buffers"] + ADAM_TEMPORARIES * largest_bytes,
                   f"{sum(p.numel() for p in graph.parameters()):,} parameters{detail}, with "
                   "their gradients, Adam's two moments and its update's temporaries",
                   device_of(cfg))


def load_dataset(path: Optional[str]) -> Dataset:
    if not path:
        raise RoundtableError("no dataset given: set train.dataset=<dir written by "
                              "task=preprocess>, or run the main job (task=main)")
    return Dataset.load(path)
