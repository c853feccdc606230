"""The small contracts every registered component of a kind fulfils.

Shapes: ``N`` points, ``R`` rays, ``M`` packed samples (no padding to a fixed count per ray),
``C`` expression-code channels. Device and dtype always follow the inputs, so every component
runs unchanged on CPU and CUDA.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Callable, Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from framework.core.errors import InputError
from framework.core.registry import ComponentConfig


def check_tensor(name: str, x: torch.Tensor, shape: Tuple[Optional[int], ...],
                 finite: bool = True) -> None:
    """Raise :class:`InputError` unless ``x`` has exactly ``shape`` (None: any size) and, for
    floats, only finite values: a wrong shape or a NaN must fail here, naming the input, not as
    a broadcasting surprise or an out-of-range index deep inside a kernel. While a graph is
    traced for export (ONNX) or compiled, the value check is skipped: it is data-dependent, and
    the exported graph's caller checks its own inputs."""
    if not isinstance(x, torch.Tensor):
        raise InputError(f"{name}: expected a tensor, got {type(x).__name__}")
    if x.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, x.shape)):
        want = ", ".join("*" if s is None else str(s) for s in shape)
        raise InputError(f"{name}: expected shape [{want}], got {list(x.shape)}")
    if (finite and x.is_floating_point() and not torch.compiler.is_compiling() and x.numel()
            and not torch.isfinite(x).all()):
        raise InputError(f"{name} contains NaN or inf")


class Encoder(nn.Module, ABC):
    """``forward(x [N, in_dim]) -> [N, out_dim]``; any N >= 0 (N = 0 gives ``[0, out_dim]``).

    ``domain`` states the input range the encoding is defined on, e.g. ``(0, 1)`` for the hash
    grid (the unit cube) or ``(-1, 1)`` for Fourier features; callers normalise into it.
    """

    in_dim: int
    out_dim: int
    domain: tuple = (-1.0, 1.0)

    def set_step(self, step: int) -> None:
        """Training step, for encoders with a schedule (coarse-to-fine windows). Default: none."""

    def check_input(self, x: torch.Tensor) -> None:
        """``x`` must be ``[N, in_dim]`` and finite (raises :class:`InputError` otherwise)."""
        check_tensor(f"{type(self).__name__} input", x, (None, self.in_dim))


#: A regulariser term a deformer returns: already weighted, summed into the loss by the trainer.
AuxLosses = Dict[str, torch.Tensor]


class Deformer(nn.Module, ABC):
    """``forward(x [N,3], code [N,C]) -> (x_canonical [N,3], aux)`` maps observed to canonical.

    ``rigid`` is True for the identity (``none``) deformer, so the graph can skip it entirely.
    ``prepare(code [C])`` lets a deformer do per-frame work once (e.g. evaluate its node network)
    before many per-sample calls with the same code; the default does nothing.
    """

    rigid: bool = False

    def prepare(self, code: torch.Tensor) -> None:
        """Cache per-frame work for one expression code; default: nothing to cache."""

    def frame_state(self, code: torch.Tensor) -> Optional[torch.Tensor]:
        """The per-frame work of ``prepare(code [C])`` as one tensor that
        :meth:`warp_with_state` applies, or None when there is none (``forward(x, codes)`` is
        then already per-sample). It lets an exported per-sample graph (ONNX) take the frame's
        work as an input instead of redoing it on every call."""
        return None

    def warp_with_state(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``x [N,3] -> x_canonical [N,3]`` under a :meth:`frame_state` result."""
        raise NotImplementedError(f"{type(self).__name__} has no per-frame state")


@dataclass
class Rays:
    """A batch of rays in the head frame: ``origins, directions [R,3]`` (unit), ``near, far [R]``."""

    origins: torch.Tensor
    directions: torch.Tensor
    near: torch.Tensor
    far: torch.Tensor

    def __len__(self) -> int:
        return self.origins.shape[0]

    def check(self) -> None:
        """Shapes ``[R,3], [R,3], [R], [R]``, finite values (``far`` may be inf), else InputError."""
        check_tensor("rays.origins", self.origins, (None, 3))
        r = self.origins.shape[0]
        check_tensor("rays.directions", self.directions, (r, 3))
        check_tensor("rays.near", self.near, (r,))
        check_tensor("rays.far", self.far, (r,), finite=False)
        if r and torch.isnan(self.far).any():
            raise InputError("rays.far contains NaN")


@dataclass
class Samples:
    """Packed samples: sample ``i`` lies on ray ``ray_indices[i]`` over ``[t_starts, t_ends]``.

    Samples of one ray are contiguous and ordered by ``t``; ``n_rays`` counts rays, including
    rays with no samples (they composite to the background).
    """

    positions: torch.Tensor  # [M, 3]
    t_starts: torch.Tensor  # [M]
    t_ends: torch.Tensor  # [M]
    ray_indices: torch.Tensor  # [M] int64
    n_rays: int
    #: ``[M, F]`` what a feature-returning ``density_fn`` gave for these samples (see
    #: ``DensityFn``), so the shading pass does not evaluate the field's geometry again; None
    #: when the sampler ran no such query.
    features: Optional[torch.Tensor] = None

    def __len__(self) -> int:
        return self.positions.shape[0]


#: ``density_fn(x [N,3]) -> sigma [N]`` (max over training expressions for non-rigid scenes),
#: or ``-> (sigma [N], features [N, F])`` at inference: a sampler that evaluates it on samples it
#: keeps returns those rows as ``Samples.features``.
DensityFn = Callable[[torch.Tensor], "torch.Tensor | Tuple[torch.Tensor, torch.Tensor]"]


class Sampler(nn.Module, ABC):
    """Places samples along rays. Stateful samplers (occupancy) keep their state as buffers.

    ``density_fn``, when given at inference, lets a sampler drop samples it can prove invisible
    (early ray termination); samplers that cannot use it ignore it.
    """

    @abstractmethod
    def sample(self, rays: Rays, training: bool,
               density_fn: Optional["DensityFn"] = None) -> Samples:
        ...

    def update(self, step: int, density_fn: DensityFn) -> None:
        """Refresh internal state from the field's density; stateless samplers ignore it."""


class Field(nn.Module, ABC):
    """Canonical radiance field: ``forward(x [M,3], dirs [M,3], code [M,C] | None)``
    ``-> (sigma [M], rgb [M,3])``; ``density(x, code)`` returns sigma alone (for occupancy)."""

    @abstractmethod
    def density(self, x: torch.Tensor, code: Optional[torch.Tensor] = None) -> torch.Tensor:
        ...


@dataclass
class FaceObservation:
    """What a pose estimator reports for one frame with a face.

    ``head_to_camera`` is the OpenCV-convention 4x4 (x right, y down, z forward) taking head-frame
    points into the camera frame; ``expression`` lives in the shared expression space of the face
    model, so a live code means what the training code meant.
    """

    head_to_camera: np.ndarray  # [4, 4]
    expression: np.ndarray  # [C]
    landmarks_2d: np.ndarray  # [L, 2] pixels
    intrinsics: np.ndarray  # [3, 3]
    confidence: float
    extras: Dict[str, np.ndarray] = field(default_factory=dict)


class PoseEstimator(ABC):
    """``estimate(landmarks [L, 2] | None, intrinsics [3, 3] | None, image_size (H, W) | None,
    confidence) -> FaceObservation | None`` (None when there is no face). Without intrinsics the
    estimator derives them from its configured field of view and ``image_size``."""

    @abstractmethod
    def estimate(self, landmarks: "Sequence | np.ndarray | None", intrinsics=None,
                 image_size: Optional[tuple] = None,
                 confidence: float = 1.0) -> Optional[FaceObservation]:
        ...


class Task(ABC):
    """A job of ``python -m framework.run task=<name>``: ``run(cfg, output_dir) -> metrics``.

    The returned metrics are written to ``<output_dir>/metrics.json``; ``cfg.objectives`` picks
    the values a sweeper optimises. Tasks read their options from the top-level sections
    (``train.*``, ``render.*``, ...) because the main job runs several tasks with one config;
    a task with options of its own overrides ``Config``.
    """

    @dataclass
    class Config(ComponentConfig):
        pass

    def __init__(self, cfg: "Task.Config"):
        self.cfg = cfg

    def check(self, cfg, output_dir) -> None:
        """Refuse, before any work, what would only fail after it (an output that cannot be
        written, a size memory cannot hold); ``run_task`` calls it first. Default: nothing."""

    @abstractmethod
    def run(self, cfg, output_dir) -> Dict[str, float]:
        ...
