"""One view of a frame's :class:`~framework.core.contracts.Splats`: the render path of a splat
field, for training and inference alike.

Colour is evaluated once per splat and view (spherical harmonics of degree 0 or 1 towards the
camera, 3DGS's ``0.5 + SH`` convention, clamped at 0), the splats are projected and binned
(framework/kernels/splatting_reference.py) and blended by the implementation
``splatter(kernels)`` names (the Warp kernels or the torch reference). The outputs are the volumetric renderer's: rgb,
opacity, depth (along the ray, normalised by the opacity, as the compositor's) and the splats
blended per pixel in the ``samples_per_ray`` slot, plus the projected centres (their gradient
drives densification) and which splats the view saw.
"""

from __future__ import annotations

from typing import Dict

import torch

from framework.core.contracts import Splats
from framework.core.errors import InputError
from framework.core.profiling import PROFILER
from framework.kernels.splatting_reference import (Splatter, bin_bands, blend_reference,
                                                   project_splats)

#: the degree-1 spherical-harmonic constant
SH_C1 = 0.4886025119029199
#: the degree-0 constant
SH_C0 = 0.28209479177387814
#: the expected-depth denominator's floor (the compositor's)
DEPTH_EPS = 1e-10


def splatter(kernels: str) -> Splatter:
    """The implementation ``kernels`` names: ``warp`` (framework/kernels/splat_warp.py,
    imported here so that ``kernels=torch`` never imports Warp) or ``torch`` (the plain-torch
    reference, framework/kernels/splatting_reference.py)."""
    if kernels == "warp":
        from framework.kernels.splat_warp import blend_fused, project_fused

        return Splatter(project_fused, blend_fused)
    return Splatter(project_splats, blend_reference)


def sh_colors(sh: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """RGB ``[N, 3]`` of SH coefficients ``[N, K, 3]`` (K = 1 or 4) seen along unit
    ``directions [N, 3]`` (camera to splat)."""
    rgb = 0.5 + SH_C0 * sh[:, 0]
    if sh.shape[1] == 4:
        x, y, z = directions[:, 0:1], directions[:, 1:2], directions[:, 2:3]
        rgb = rgb + SH_C1 * (-y * sh[:, 1] + z * sh[:, 2] - x * sh[:, 3])
    elif sh.shape[1] != 1:
        raise InputError(f"splats: {sh.shape[1]} SH coefficients per channel; 1 or 4 supported")
    return rgb.clamp(min=0.0)


def rasterise(splats: Splats, K: torch.Tensor, camera_to_head: torch.Tensor, height: int,
              width: int, background: torch.Tensor, splatter: Splatter, max_splats: int
              ) -> Dict[str, torch.Tensor]:
    """``rgb [H, W, 3]``, ``opacity``, ``depth``, ``samples_per_ray`` ``[H, W]``, and
    ``means2d [N, 2]`` (the projected centres) and ``visible [N]``, with ``splatter``'s
    projection and blend (``splatter(kernels)``). ``max_splats``: a count beyond it is refused
    before anything is allocated for the view."""
    if len(splats) > max_splats:
        raise InputError(f"splatting: {len(splats):,} splats exceed the limit of "
                         f"{max_splats:,} (field.max_gaussians)")
    K = K.to(splats.means)
    camera_to_head = camera_to_head.to(splats.means)
    # the Table 4.1 categories: where the splats land is the march, their blend the composite
    with PROFILER.section("render.raymarching"):
        projected = splatter.project(splats.means, splats.rotations, splats.scales, K,
                                     camera_to_head, height, width)
        bins = bin_bands(projected, height, width)
    with PROFILER.section("model.field"):
        directions = torch.nn.functional.normalize(splats.means - camera_to_head[:3, 3], dim=-1)
        colors = sh_colors(splats.sh, directions)
    with PROFILER.section("render.composite"):
        out = splatter.blend(projected, splats.opacities, colors, background.to(splats.means),
                             bins)
    opacity = 1.0 - out["T"]
    # z-depth -> distance along each pixel's ray (pixel_rays' unit directions)
    rows, cols = torch.meshgrid(torch.arange(height, device=K.device, dtype=K.dtype),
                                torch.arange(width, device=K.device, dtype=K.dtype),
                                indexing="ij")
    stretch = torch.sqrt(((cols.reshape(-1) + 0.5 - K[0, 2]) / K[0, 0]) ** 2 +
                         ((rows.reshape(-1) + 0.5 - K[1, 2]) / K[1, 1]) ** 2 + 1.0)
    depth = out["depth_sum"] * stretch / opacity.clamp(min=DEPTH_EPS)
    return {"rgb": out["rgb"].reshape(height, width, 3),
            "opacity": opacity.reshape(height, width),
            "depth": depth.reshape(height, width),
            "samples_per_ray": out["count"].to(opacity.dtype).reshape(height, width),
            "means2d": projected.means2d, "visible": projected.visible}
