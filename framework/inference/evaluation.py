"""Quality and cost of a trained avatar on held-out frames and ground-truth novel views.

Self-reenactment: a held-out frame is rendered with its own camera and expression code and
compared with the (masked) photo. On the synthetic data the novel views are ground-truth renders
of the same frames from other round-table seats. Metric keys are stable: ``task=report`` and
the sweepers' ``objectives`` read them by name.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch

from framework.core.config import InferenceConfig
from framework.core.images import write_png
from framework.core.memory import peak_memory_mb
from framework.data.dataset import Dataset
from framework.inference.avatar import Avatar
from framework.rendering.renderer import Renderer


def image_metrics(render: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor
                  ) -> Dict[str, float]:
    """PSNR and SSIM (kornia) over the whole image, L1 inside the mask; images ``[H, W, 3]``."""
    from kornia.metrics import psnr, ssim

    a, b = render.permute(2, 0, 1)[None], truth.permute(2, 0, 1)[None]
    inside = mask > 0.5
    l1 = (render - truth).abs().mean(dim=-1)[inside].mean().item() if inside.any() else 0.0
    return {"psnr": psnr(a, b, 1.0).item(), "ssim": ssim(a, b, 11).mean().item(), "l1": l1}


def side_by_side(render: Dict[str, torch.Tensor], truth: torch.Tensor) -> torch.Tensor:
    """truth | render | error (x4, clipped) | depth (normalised over the head), ``[H, 4W, 3]``."""
    error = ((render["rgb"] - truth).abs().mean(-1, keepdim=True) * 4).clamp(0, 1).expand(-1, -1, 3)
    depth = render["depth"]
    hit = render["opacity"] > 0.5
    if hit.any():
        lo, hi = depth[hit].min(), depth[hit].max()
        depth = torch.where(hit, 1 - (depth - lo) / (hi - lo + 1e-8), torch.zeros_like(depth))
    return torch.cat([truth, render["rgb"], error, depth[..., None].expand(-1, -1, 3)], dim=1)


def _summarise(prefix: str, rows: List[Dict[str, float]]) -> Dict[str, float]:
    if not rows:
        return {}
    return {f"{k}_{prefix}": float(np.mean([r[k] for r in rows])) for k in rows[0]}


def render_held_out(avatar: Avatar, renderer: Renderer, val: Dict[str, torch.Tensor], i: int,
                    size: Tuple[int, int]) -> Dict[str, torch.Tensor]:
    """Held-out frame ``i`` of ``val`` (``Dataset.tensors("val")``) with its own camera and code."""
    frame = renderer.prepare(avatar.normalise(val["expressions"][i]))
    return renderer.render_view(val["intrinsics"][i], val["cameras"][i], size[0], size[1], frame)


def interleaved_ms_per_frame(checkpoints: Mapping[str, Path], rounds: int, frames: int,
                             device: str = "cpu", options: Optional[InferenceConfig] = None
                             ) -> Dict[str, float]:
    """Median ms per held-out frame of each checkpoint, all timed round-robin in one process.

    Why: a sweep's jobs run one after another, so each job's own timing meets a different
    moment of a shared machine; interleaving frame by frame spreads the load's drift over every
    configuration alike, so the ratios between them hold. Each avatar renders its own dataset's
    first ``frames`` held-out frames at the dataset's size, after one untimed warm-up render.
    """
    from framework.inference.avatar import load_avatar

    avatars = {name: load_avatar(path, device) for name, path in checkpoints.items()}
    renderers = {name: a.renderer(options or InferenceConfig()) for name, a in avatars.items()}
    loaded: Dict[str, Tuple[Dict, Tuple[int, int]]] = {}  # one load per distinct dataset
    for avatar in avatars.values():
        if str(avatar.dataset) not in loaded:
            dataset = Dataset.load(avatar.dataset)
            loaded[str(avatar.dataset)] = (dataset.tensors("val", device=device),
                                           dataset.image_size)
    views = {name: loaded[str(avatar.dataset)] for name, avatar in avatars.items()}
    seconds: Dict[str, List[float]] = {name: [] for name in avatars}
    for name, avatar in avatars.items():  # untimed warm-up
        val, size = views[name]
        render_held_out(avatar, renderers[name], val, 0, size)
    for _ in range(rounds):
        for name, avatar in avatars.items():
            val, size = views[name]
            for i in range(min(frames, len(val["images"]))):
                start = time.perf_counter()
                render_held_out(avatar, renderers[name], val, i, size)
                seconds[name].append(time.perf_counter() - start)
    return {name: 1000.0 * float(np.median(s)) for name, s in seconds.items()}


def evaluate(avatar: Avatar, renderer: Renderer, dataset: Dataset, output_dir: Path,
             max_frames: int = 0, max_novel: int = 0) -> Dict[str, float]:
    bg, device = avatar.background, avatar.device
    val = dataset.tensors("val", device=device)
    n = len(val["images"]) if not max_frames else min(max_frames, len(val["images"]))
    height, width = dataset.image_size
    rows, seconds, spr = [], [], []
    if n:  # one untimed render first: lazy allocations and per-frame set-up are not the cost
        render_held_out(avatar, renderer, val, 0, (height, width))
    for i in range(n):
        start = time.perf_counter()
        out = render_held_out(avatar, renderer, val, i, (height, width))
        seconds.append(time.perf_counter() - start)
        spr.append(out["samples_per_ray"].mean().item())
        mask = val["masks"][i]
        truth = val["images"][i] * mask[..., None] + bg * (1 - mask[..., None])
        rows.append(image_metrics(out["rgb"], truth, mask))
        if i == 0:
            write_png(output_dir / "eval_val.png", side_by_side(out, truth))
    metrics = _summarise("val", rows)

    novel = dataset.novel_views()
    novel = novel if not max_novel else novel[:max_novel]
    ids = {int(fid): k for k, fid in enumerate(dataset.ids())}
    all_codes = torch.from_numpy(dataset.expressions()).to(device)
    novel_rows = []
    for k, view in enumerate(novel):
        code = avatar.normalise(all_codes[ids[view.frame]])
        out = renderer.render_view(torch.from_numpy(view.intrinsics).float().to(device),
                                   torch.from_numpy(view.camera_to_head).float().to(device),
                                   height, width, renderer.prepare(code))
        mask = torch.from_numpy(view.mask).float().to(device) / 255.0
        image = torch.from_numpy(view.image).float().to(device) / 255.0
        truth = image * mask[..., None] + bg * (1 - mask[..., None])
        novel_rows.append(image_metrics(out["rgb"], truth, mask))
        if k == 0:
            write_png(output_dir / "eval_novel.png", side_by_side(out, truth))
    metrics.update(_summarise("novel", novel_rows))
    metrics.update({"frames_val": n, "views_novel": len(novel_rows),
                    "ms_per_frame": 1000.0 * float(np.median(seconds)) if seconds else float("nan"),
                    "samples_per_ray": float(np.mean(spr)) if spr else float("nan"),
                    "peak_memory_mb": peak_memory_mb(device)})
    return metrics
