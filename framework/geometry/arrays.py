"""numpy-or-torch in, same kind out: the small glue that lets geometry helpers serve both
the numpy capture code and the torch training code without twins of each function."""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
import torch

from framework.core.errors import InputError


def tensor(x, like: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``x`` as a tensor: on ``like``'s device and dtype when given, else floats kept, ints -> f64."""
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    if like is not None:
        return t.to(device=like.device, dtype=like.dtype)
    return t if t.is_floating_point() else t.to(torch.float64)


def same_kind(result: torch.Tensor, given) -> "np.ndarray | torch.Tensor":
    """Hand ``result`` back as numpy when the caller passed numpy (or a list)."""
    return result if isinstance(given, torch.Tensor) else result.cpu().numpy()


def check_shape(name: str, x: torch.Tensor, tail: Tuple[int, ...]) -> None:
    """Raise :class:`InputError` unless ``x`` ends in shape ``tail`` and is finite."""
    if x.ndim < len(tail) or tuple(x.shape[-len(tail):]) != tail:
        raise InputError(f"{name}: expected shape [..., {', '.join(map(str, tail))}], "
                         f"got {list(x.shape)}")
    if x.is_floating_point() and not torch.isfinite(x).all():
        raise InputError(f"{name} contains NaN or inf")
