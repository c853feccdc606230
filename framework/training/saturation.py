"""Is the colour head still learning? The share of its outputs stuck at 0 or 1 where the field
is visible.

A colour head in saturation gets no gradient: the field then fits the frames with density alone
and renders ``R = G = B = opacity`` (issue 19's white head on a turning clip). The head's
activation guards against it (``plugins/fields/heads.py``); this probe is what tells the user
when a run is in that state anyway (an older checkpoint, a plugin field with its own head).
"""

from __future__ import annotations

import math

import torch

from framework.core.contracts import Field

#: an output this close to 0 or 1 (or beyond, with the widened sigmoid) counts as saturated.
SATURATED_WITHIN = 1e-4
#: a point counts as visible when one step of 1/256 of the box diagonal there has this opacity.
VISIBLE_ALPHA = 0.05
#: warn when more than this share of the visible points' colour channels are saturated.
WARN_SHARE = 0.5


@torch.no_grad()
def color_saturation(field: Field, aabb: torch.Tensor, code, points: int = 4096,
                     seed: int = 0) -> float:
    """The share of colour channels at 0 or 1 over ``points`` random canonical points of the
    box whose density is visible (NaN when fewer than 64 are: nothing to judge yet)."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = aabb[:3].cpu(), aabb[3:].cpu()
    x = (lo + (hi - lo) * torch.rand(points, 3, generator=g)).to(aabb.device)
    dirs = torch.nn.functional.normalize(torch.randn(points, 3, generator=g), dim=1)
    codes = None if code is None else code.reshape(1, -1).expand(points, -1)
    sigma, rgb = field(x, dirs.to(aabb.device), codes)
    step = float((hi - lo).norm()) / 256.0
    visible = -torch.expm1(-sigma * step) > VISIBLE_ALPHA
    if int(visible.sum()) < 64:
        return math.nan
    rgb = rgb[visible]
    stuck = (rgb >= 1.0 - SATURATED_WITHIN) | (rgb <= SATURATED_WITHIN)
    return float(stuck.float().mean())


def saturation_warning(share: float, step: int) -> str:
    """The line a run prints when ``share`` is above :data:`WARN_SHARE` (else '')."""
    if not share > WARN_SHARE:
        return ""
    return (f"warning: at step {step}, {100 * share:.0f}% of the colour head's outputs at "
            "visible points are saturated at 0 or 1: it gets no gradient there and the avatar "
            "renders grey (colour = opacity); lower train.lr or check the cameras")
