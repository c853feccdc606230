"""Fourier features (NeRF's positional encoding) with Nerfies' coarse-to-fine window.

``gamma(x) = (x, sin(2^k pi x), cos(2^k pi x))`` for ``k < L``, per input dimension, on the
scaled input ``s * x``. The window ``w_k(alpha) = (1 - cos(pi clamp(alpha - k, 0, 1))) / 2`` with
``alpha = L * step / anneal_steps`` switches frequencies on one after another, so a deformation
field first fits the coarse motion (Park et al., Nerfies, 2021).

Float32 limit: the top argument ``2^k pi s R`` (``R`` the largest ``|x|`` of the domain) is
rounded to half an ulp. At ``2^24`` the float32 spacing is 2, so the phase is known only to
+-1 rad and worse beyond: sin/cos of frequency ``k`` carry (almost) no information about the
input once ``2^k pi s R >= 2^24``. :func:`float32_frequency_limit` gives the largest useful ``L``;
a config above it warns (it is still legal in float64).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from framework.core.contracts import Encoder
from framework.core.errors import ConfigError
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import Rule, above, at_least, check_ranges

#: float32 has a 24-bit significand: integers (and phases, in radians) are exact below 2^24.
_FLOAT32_EXACT_BELOW = 2.0 ** 24


def float32_frequency_limit(radius: float) -> int:
    """Largest ``L`` whose frequencies ``k < L`` keep float32 phase errors below 1 rad for
    inputs ``|x| <= radius``: the ``k`` with ``2^k * pi * radius < 2^24``."""
    if radius <= 0:
        raise ConfigError(f"fourier: input radius {radius} must be positive")
    return max(0, math.ceil(math.log2(_FLOAT32_EXACT_BELOW / (math.pi * radius))))


def octave_turns(x: torch.Tensor, num_frequencies: int) -> torch.Tensor:
    """``2^k x mod 2`` for ``k < L``, ``[..., L]``, by repeated doubling.

    Doubling and ``mod 2`` are exact in binary floating point, so the phases ``pi (2^k x mod 2)``
    are exact for the given (rounded) ``x`` and never overflow: ``2^k x`` itself would reach inf
    (and ``sin(inf) = NaN``) at ``k = 128`` in float32 or ``k = 16`` in float16.
    """
    turns = [torch.remainder(x, 2.0)]
    for _ in range(num_frequencies - 1):
        turns.append(torch.remainder(2.0 * turns[-1], 2.0))
    return torch.stack(turns, dim=-1)


@register("encoder", "fourier")
class FourierEncoder(Encoder):
    """NeRF Fourier features, optional input pass-through and coarse-to-fine annealing."""

    @dataclass
    class Config(ComponentConfig):
        #: octaves L: sin and cos of 2^k pi x for k < L, per input axis.
        num_frequencies: int = 6
        #: the input itself joins the features (the identity alongside the sines).
        include_input: bool = True
        #: inputs are multiplied by this before encoding (the domain stays [-1, 1]).
        input_scale: float = 1.0
        #: steps over which the window opens all frequencies; 0 = all on from the start.
        anneal_steps: int = 0

        def __post_init__(self):
            check_ranges("encoder", self, input_scale=above(0), anneal_steps=at_least(0),
                         num_frequencies=Rule(lambda v: v > 0 or (v == 0 and self.include_input),
                                              ">= 0, and > 0 with include_input=false (else "
                                              "it encodes nothing)"))

    domain = (-1.0, 1.0)

    def __init__(self, cfg: Config, in_dim: int):
        super().__init__()
        self.cfg = cfg
        self.in_dim = in_dim
        self.num_frequencies = cfg.num_frequencies
        self.out_dim = in_dim * (int(cfg.include_input) + 2 * cfg.num_frequencies)
        limit = float32_frequency_limit(cfg.input_scale * max(abs(v) for v in self.domain))
        if cfg.num_frequencies > limit:
            warnings.warn(f"fourier: num_frequencies={cfg.num_frequencies} exceeds the float32 "
                          f"limit {limit} for inputs in {self.domain} scaled by "
                          f"{cfg.input_scale}: the top frequencies are rounding noise in "
                          "float32", UserWarning, stacklevel=2)
        # alpha is state (not recomputed from a step the caller may forget to pass after a
        # restore), so a loaded checkpoint renders with the window it was trained with.
        full = float(cfg.num_frequencies) if cfg.anneal_steps == 0 else 0.0
        self.register_buffer("alpha", torch.tensor(full))

    def set_step(self, step: int) -> None:
        if self.cfg.anneal_steps:
            progress = min(max(step, 0) / self.cfg.anneal_steps, 1.0)
            self.alpha.fill_(self.num_frequencies * progress)

    def window(self) -> torch.Tensor:
        """Per-frequency weights ``[L]`` in [0, 1] for the current ``alpha``."""
        k = torch.arange(self.num_frequencies, device=self.alpha.device, dtype=self.alpha.dtype)
        return 0.5 * (1.0 - torch.cos(math.pi * (self.alpha - k).clamp(0.0, 1.0)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        xs = x * self.cfg.input_scale
        parts = [xs] if self.cfg.include_input else []
        if self.num_frequencies:
            phase = octave_turns(xs, self.num_frequencies) * math.pi  # [N, D, L]
            w = self.window().to(x.dtype)
            parts += [(torch.sin(phase) * w).flatten(1), (torch.cos(phase) * w).flatten(1)]
        return torch.cat(parts, dim=1)
