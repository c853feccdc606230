"""NeRF-W's test-time protocol for avatars with per-frame refinement (issue 19).

A held-out frame's tracker camera and code are not what training refined its own frames to,
so scoring it as is mixes the field's quality with the tracker's error on that frame. Here the
frame's camera (se(3)), code offset and colour affine are fitted on the **left half** of its
image with the field frozen, and the render is scored on the **right half** only -- the fit
never sees a pixel it is scored on. The same score without the fit is reported beside it.
"""

from __future__ import annotations

from typing import Dict

import torch

from framework.core.config import InferenceConfig
from framework.geometry.cameras import pixel_rays
from framework.inference.evaluation import image_metrics


def _half(width: int, right: bool) -> slice:
    return slice(width // 2, width) if right else slice(0, width // 2)


def fit_and_score(avatar, renderer, val: Dict[str, torch.Tensor], i: int, steps: int,
                  refiner, rays_per_step: int = 1024, seed: int = 0) -> Dict[str, float]:
    """``psnr``/``ssim``/... of held-out frame ``i``'s right half, after fitting its camera,
    code and appearance on its left half (``ttf_``) and without (``right_``) with the refiner
    config ``refiner`` (``evaluate.test_time_fit_refiner``)."""
    from framework.core import registry

    graph, device = avatar.graph, avatar.device
    K, c2h = val["intrinsics"][i], val["cameras"][i]
    H, W = val["masks"].shape[1:]
    mask = val["masks"][i]
    bg = avatar.background
    truth = val["images"][i] * mask[..., None] + bg * (1 - mask[..., None])
    code = avatar.normalise(val["expressions"][i])
    fit = registry.build("refiner", refiner, where="evaluate.test_time_fit_refiner",
                         frames=1, code_dim=graph.code_dim).to(device)
    optimizer = torch.optim.Adam(fit.param_groups(1e-2), betas=(0.9, 0.99), eps=1e-15)
    g = torch.Generator().manual_seed(seed)
    frozen = [p.requires_grad for p in graph.parameters()]
    graph.requires_grad_(False)
    zero = torch.zeros(max(rays_per_step, H * W), dtype=torch.long, device=device)
    try:
        for _ in range(steps):
            row = torch.randint(H, (rays_per_step,), generator=g).to(device)
            col = torch.randint(W // 2, (rays_per_step,), generator=g).to(device)  # left half
            rays = pixel_rays(K, fit.cameras(zero[:1], c2h[None])[0], H, W,
                              pixels=torch.stack([col, row], 1), aabb=graph.aabb)
            frame = zero[:rays_per_step]
            codes = fit.codes(frame, code.expand(rays_per_step, -1)) if graph.code_dim else None
            out = graph.render_rays(rays, codes, training=True, background=bg,
                                    compositor=renderer.compositor)
            rgb = fit.appearance(frame, out["rgb"], out["opacity"], bg)
            loss = torch.nn.functional.mse_loss(rgb, truth[row, col]) + fit.prior_loss()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    finally:
        for p, flag in zip(graph.parameters(), frozen):
            p.requires_grad_(flag)
    right = _half(W, True)
    scores = {}
    with torch.no_grad():
        for prefix, camera, frame_code, refiner in (
                ("right", c2h, code, None),
                ("ttf", fit.cameras(zero[:1], c2h[None])[0],
                 fit.codes(zero[:1], code[None])[0] if graph.code_dim else None, fit)):
            out = renderer.render_view(K, camera, H, W, renderer.prepare(frame_code))
            rgb = out["rgb"]
            if refiner is not None:
                rgb = refiner.appearance(zero[:H * W], rgb.reshape(-1, 3),
                                         out["opacity"].reshape(-1), bg).reshape(H, W, 3)
            metrics = image_metrics(rgb[:, right], truth[:, right], mask[:, right])
            scores.update({f"{k}_{prefix}": v for k, v in metrics.items()})
    return scores


def test_time_fit(avatar, dataset, steps: int, refiner, max_frames: int = 0
                  ) -> Dict[str, float]:
    """The mean right-half scores over the held-out frames (``*_ttf_val``, ``*_right_val``)."""
    import numpy as np

    val = dataset.tensors("val", device=avatar.device)
    n = len(val["images"]) if not max_frames else min(max_frames, len(val["images"]))
    renderer = avatar.renderer(InferenceConfig(kernels="torch"))
    rows = [fit_and_score(avatar, renderer, val, i, steps, refiner) for i in range(n)]
    if not rows:
        return {}
    return {f"{k}_val": float(np.mean([r[k] for r in rows])) for k in rows[0]}


def refined_scores(avatar, dataset, opts):
    """The test-time fit's right-half scores of an avatar trained with a refiner ({} else)."""
    from framework.core import registry

    if not registry.get("refiner", avatar.refiner).cls.corrects or not opts.test_time_fit_steps:
        return {}
    return test_time_fit(avatar, dataset, opts.test_time_fit_steps, opts.test_time_fit_refiner,
                         opts.max_frames)
