"""Axis-aligned boxes: validation, ray intersection (slab method), normalisation into a domain.

An AABB is a tensor ``[6]``: ``xmin, ymin, zmin, xmax, ymax, zmax``. The scene box bounds
everything the field models, so samplers clip rays to it and fields normalise into it.
"""

from __future__ import annotations

from typing import Tuple

import torch

from framework.core.errors import ConfigError


def check_aabb(aabb) -> torch.Tensor:
    """``aabb`` as a float tensor ``[6]`` with ``max > min`` on every axis, else ConfigError."""
    box = torch.as_tensor(aabb)
    if not box.is_floating_point():
        box = box.to(torch.get_default_dtype())
    if box.shape != (6,):
        raise ConfigError(f"aabb: expected 6 numbers (xmin, ymin, zmin, xmax, ymax, zmax), "
                          f"got shape {list(box.shape)}")
    if not torch.isfinite(box).all() or not (box[3:] > box[:3]).all():
        raise ConfigError(f"aabb {box.tolist()}: needs finite values with max > min on each axis")
    return box


def ray_aabb(origins: torch.Tensor, directions: torch.Tensor,
             aabb: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances ``t_enter, t_exit [R]`` of rays ``o + t d`` through the box.

    A ray misses when ``t_enter > t_exit``. Axis-parallel rays (``d_i = 0``) are handled
    exactly: inside the slab that axis constrains nothing, outside it the ray misses (the naive
    ``(b - o) / d`` gives ``0 / 0 = NaN`` for an origin on the slab's plane).
    """
    lo, hi = aabb[:3].to(origins), aabb[3:].to(origins)
    parallel = directions == 0
    safe_d = torch.where(parallel, torch.ones_like(directions), directions)
    t_lo, t_hi = (lo - origins) / safe_d, (hi - origins) / safe_d
    t_near, t_far = torch.minimum(t_lo, t_hi), torch.maximum(t_lo, t_hi)
    inside = (origins >= lo) & (origins <= hi)
    inf = torch.full_like(t_near, float("inf"))
    t_near = torch.where(parallel, torch.where(inside, -inf, inf), t_near)
    t_far = torch.where(parallel, torch.where(inside, inf, -inf), t_far)
    return t_near.amax(dim=-1), t_far.amin(dim=-1)


def clip_rays(rays, aabb: torch.Tensor):
    """``(t0, t1, hit) [R]``: each ray's ``[near, far]`` cut to the box; ``hit`` if non-empty."""
    t_enter, t_exit = ray_aabb(rays.origins, rays.directions, aabb)
    t0 = torch.maximum(rays.near, t_enter)
    t1 = torch.minimum(rays.far, t_exit)
    return t0, t1, t1 > t0


def normalize(x: torch.Tensor, aabb: torch.Tensor, domain: Tuple[float, float]) -> torch.Tensor:
    """Map points of the box affinely onto ``domain**3`` (e.g. the hash grid's unit cube)."""
    lo, hi = aabb[:3].to(x), aabb[3:].to(x)
    return domain[0] + (x - lo) / (hi - lo) * (domain[1] - domain[0])
