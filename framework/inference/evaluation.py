"""Quality and cost of a trained avatar on held-out frames and ground-truth novel views.

Self-reenactment: a held-out frame (the last 10% of the clip) is rendered with its own camera
and expression code and compared with the (masked) photo, over the whole crop and over the mask
(``image_metrics``). On the synthetic data the novel views are ground-truth renders of the same
frames from other round-table seats. Metric keys (listed in ``framework/tasks/evaluate.py``) are
stable: ``task=report`` and the sweepers' ``objectives`` read them by name.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch

from framework.core.config import InferenceConfig
from framework.core.images import psnr, write_png
from framework.core.memory import peak_memory_mb
from framework.data.dataset import Dataset
from framework.rendering.avatar import Avatar
from framework.rendering.renderer import Renderer


def image_metrics(render: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor
                  ) -> Dict[str, float]:
    """PSNR and SSIM over the whole crop and over the mask; L1 inside the mask.

    ``render``/``truth`` ``[H, W, 3]`` in [0, 1], the truth already composited onto the render
    background with ``mask`` ``[H, W]``. Whole crop (``psnr``, ``ssim``): every pixel counts,
    background included -- INSTA's and FlashAvatar's protocol (masked truth on a constant
    background, scored over the full image). Masked (``psnr_masked``, ``ssim_masked``): only
    pixels with ``mask > 0.5`` count -- the squared error and kornia's SSIM map (11-px windows,
    which still see the background next to the silhouette) are averaged over them -- so an easy
    background cannot lift the score. PSNR uses ``framework.core.images.psnr`` (MSE floored at 1e-12: identical
    images score 120 dB, not inf); the masked values are NaN for an empty mask.
    """
    from kornia.metrics import ssim

    a, b = render.permute(2, 0, 1)[None], truth.permute(2, 0, 1)[None]
    inside = mask > 0.5
    squared = ((render - truth) ** 2).mean(dim=-1)
    ssim_map = ssim(a, b, 11)[0].mean(dim=0)
    metrics = {"psnr": psnr(squared.mean().item()), "ssim": ssim_map.mean().item()}
    if inside.any():
        metrics.update(psnr_masked=psnr(squared[inside].mean().item()),
                       ssim_masked=ssim_map[inside].mean().item(),
                       l1=(render - truth).abs().mean(dim=-1)[inside].mean().item())
    else:
        metrics.update(psnr_masked=float("nan"), ssim_masked=float("nan"), l1=0.0)
    return metrics


#: the regions ``region_metrics`` scores, in the order of ``region_map``'s labels 1..4
REGIONS = ("face", "hair", "border", "background")
#: the mask border's half-width in pixels (the silhouette, where masks and splats disagree)
BORDER_PX = 2


def region_map(mask: torch.Tensor, landmarks: np.ndarray) -> torch.Tensor:
    """``[H, W]`` labels: 1 face (inside the convex hull of the frame's 2-D landmarks), 2 hair
    (the rest of the mask: hair, ears, neck), 3 border (within ``BORDER_PX`` of the mask's
    edge), 4 background -- so a score says *where* an avatar is wrong, not only how much."""
    import cv2
    import torch.nn.functional as F

    inside = (mask > 0.5).float()[None, None]
    k = 2 * BORDER_PX + 1
    grown = F.max_pool2d(inside, k, 1, BORDER_PX)[0, 0] > 0
    shrunk = -F.max_pool2d(-inside, k, 1, BORDER_PX)[0, 0] > 0
    hull = np.zeros(mask.shape, np.uint8)
    points = np.asarray(landmarks, np.float32).reshape(-1, 2)
    points = points[np.isfinite(points).all(1)]
    if len(points) >= 3:
        cv2.fillConvexPoly(hull, cv2.convexHull(points).astype(np.int32), 1)
    face = torch.from_numpy(hull.astype(bool)).to(mask.device)
    labels = torch.full(mask.shape, 4, dtype=torch.uint8, device=mask.device)
    labels[shrunk] = 2
    labels[shrunk & face] = 1
    labels[grown & ~shrunk] = 3
    return labels


def region_metrics(render: torch.Tensor, truth: torch.Tensor, labels: torch.Tensor
                   ) -> Dict[str, float]:
    """PSNR per region of ``region_map`` (``psnr_face``, ``psnr_hair``, ``psnr_border``,
    ``psnr_background``; NaN for a region the frame lacks)."""
    squared = ((render - truth) ** 2).mean(dim=-1)
    out = {}
    for label, name in enumerate(REGIONS, start=1):
        part = labels == label
        out[f"psnr_{name}"] = psnr(squared[part].mean().item()) if part.any() else float("nan")
    return out


def error_regions(render: torch.Tensor, truth: torch.Tensor, labels: torch.Tensor
                  ) -> torch.Tensor:
    """truth | render | error (x4) | the regions (face red, hair green, border blue,
    background black), ``[H, 4W, 3]``: where the error sits, at a glance."""
    error = ((render - truth).abs().mean(-1, keepdim=True) * 4).clamp(0, 1).expand(-1, -1, 3)
    palette = torch.tensor([[0, 0, 0], [1, 0.2, 0.2], [0.2, 0.8, 0.2], [0.3, 0.4, 1], [0, 0, 0]],
                           device=render.device)
    return torch.cat([truth, render, error, palette[labels.long()]], dim=1)


def _mean_ignoring_nan(values: List[float]) -> float:
    finite = [v for v in values if v == v]
    return float(np.mean(finite)) if finite else float("nan")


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
    return {f"{k}_{prefix}": _mean_ignoring_nan([r[k] for r in rows]) for k in rows[0]}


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
    from framework.rendering.avatar import load_avatar

    avatars = {name: load_avatar(path, device) for name, path in checkpoints.items()}
    renderers = {name: a.renderer(options or InferenceConfig()) for name, a in avatars.items()}
    loaded: Dict[str, Tuple[Dict, Tuple[int, int]]] = {}  # one load per distinct dataset
    views = {}
    for name, avatar in avatars.items():
        dataset = avatar.training_dataset()
        if dataset.digest not in loaded:
            loaded[dataset.digest] = (dataset.tensors("val", device=device), dataset.image_size)
        views[name] = loaded[dataset.digest]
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
    """The metrics of ``framework/tasks/evaluate.py``. Excluded frames are not scored: held-out
    ones (``Dataset`` leaves them out of the split) are counted, and novel views of them
    (their pose and code come from an occluded or badly fitted frame) are skipped."""
    bg, device = avatar.background, avatar.device
    val = dataset.tensors("val", device=device)
    landmarks = dataset.landmarks("val")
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
        labels = region_map(mask, landmarks[i])
        rows.append({**image_metrics(out["rgb"], truth, mask),
                     **region_metrics(out["rgb"], truth, labels)})
        if i == 0:
            write_png(output_dir / "eval_val.png", side_by_side(out, truth))
            write_png(output_dir / "error_regions.png", error_regions(out["rgb"], truth, labels))
    metrics = _summarise("val", rows)

    excluded = dataset.excluded()
    novel = [v for v in dataset.novel_views() if v.frame not in excluded]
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
    metrics.update({"frames_val": n, "frames_val_excluded": len(dataset.excluded("val")),
                    "views_novel": len(novel_rows),
                    "ms_per_frame": 1000.0 * float(np.median(seconds)) if seconds else float("nan"),
                    "samples_per_ray": float(np.mean(spr)) if spr else float("nan"),
                    "peak_memory_mb": peak_memory_mb(device)})
    return metrics


def headline(metrics: Mapping[str, float], output_dir: Path) -> str:
    """The main job's closing summary: held-out, novel-view and seat scores, speed, outputs."""
    def fmt(key, unit=""):
        value = metrics.get(key)
        return "n/a" if value is None else f"{value:.2f}{unit}"

    return "\n".join([
        f"Roundtable main job finished: {output_dir}",
        f"  held-out frames:  PSNR {fmt('psnr_val', ' dB')}, SSIM {fmt('ssim_val')} "
        f"(masked: {fmt('psnr_masked_val', ' dB')}, {fmt('ssim_masked_val')})",
        f"  novel views:      PSNR {fmt('psnr_novel', ' dB')}, SSIM {fmt('ssim_novel')} "
        f"(masked: {fmt('psnr_masked_novel', ' dB')}, {fmt('ssim_masked_novel')})",
        f"  seats:            clip covers {fmt('coverage_yaw_deg', ' deg')} of yaw, "
        f"{fmt('seats_extrapolated')} seats extrapolated, depth error at the seats "
        f"<= {fmt('seat_depth_error_mm_max', ' mm')}",
        f"  render:           {fmt('ms_per_frame', ' ms')}/frame, "
        f"{fmt('samples_per_ray')} samples/ray",
        f"  outputs:          {output_dir / 'evaluate'} (side-by-side PNGs), "
        f"{output_dir / 'render'} (seats.png, turntable.mp4), train/checkpoint.pt",
    ])
