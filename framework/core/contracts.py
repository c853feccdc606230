"""The small contracts every registered component of a kind fulfils.

Shapes: ``N`` points, ``R`` rays, ``M`` packed samples (no padding to a fixed count per ray),
``C`` expression-code channels. Device and dtype always follow the inputs, so every component
runs unchanged on CPU and CUDA.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from omegaconf import MISSING

from framework.core.errors import InputError


@dataclass
class ComponentConfig:
    """Base of every component schema: ``name`` is the registry name that builds it."""

    name: str = MISSING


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
    #: a multiresolution grid's cells per side at each level (``task=analyze`` compares them
    #: with the detail a dataset holds); None: the encoding has no grid levels.
    resolutions: Optional[List[int]] = None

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
    Per-frame work is stateless: ``frame_state(code [C])`` computes it once (e.g. dq_grid's node
    transforms) and ``warp_with_state(x, state)`` applies it; the renderer keeps the state in its
    immutable ``FrameContext``, so nothing per-frame lives on the module.
    """

    rigid: bool = False

    def frame_state(self, code: torch.Tensor) -> Optional[torch.Tensor]:
        """The per-frame work for one code ``[C]`` as one tensor that :meth:`warp_with_state`
        applies, or None when there is none (``forward(x, codes)`` is then already per-sample).
        It also lets an exported per-sample graph (ONNX) take the frame's work as an input."""
        return None

    def warp_with_state(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``x [N,3] -> x_canonical [N,3]`` under a :meth:`frame_state` result."""
        raise NotImplementedError(f"{type(self).__name__} has no per-frame state")

    def on_grid_update(self, grid: "OccupancyGrid") -> None:
        """Follow the sampler's occupancy grid after it changed (dq_grid keeps its nodes in
        occupied cells). Default: nothing to follow."""

    def frame_warp(self, points: torch.Tensor) -> nn.Module:
        """The deformer's per-frame work on fixed ``points [N, 3]`` as a module ``code [C] ->
        moved points [N, 3]``: what a receiver evaluates per frame (the web package exports it
        as ONNX, framework/inference/web/deformer_graph.py, so a deformer plugin reaches the
        browser with no JavaScript of its own). The default composes :meth:`frame_state` and
        :meth:`warp_with_state` (or ``forward`` when there is no state); a deformer whose
        per-point work depends on the points alone (dq_grid's neighbours) overrides it to do
        that work once, here."""
        return FixedPointsWarp(self, points)


class FixedPointsWarp(nn.Module):
    """:meth:`Deformer.frame_warp`'s default: the deformer at fixed points for one code."""

    def __init__(self, deformer: Deformer, points: torch.Tensor):
        super().__init__()
        self.deformer = deformer
        self.register_buffer("points", points.detach().clone())

    def forward(self, code: torch.Tensor) -> torch.Tensor:
        state = self.deformer.frame_state(code)
        if state is not None:
            return self.deformer.warp_with_state(self.points, state)
        return self.deformer(self.points, code.reshape(1, -1).expand(len(self.points), -1))[0]


class OccupancyGrid(ABC):
    """What a sampler with an occupancy grid shares with the rest of the graph (the deformer's
    nodes, baking, the warp grid, culling, carving an untrained graph).

    ``res`` cells per side over ``aabb [6]`` (framework/geometry/grid.py conventions);
    ``occupied [res^3]`` bool; the marching rule -- ``step_size``, ``cone_angle`` (0: fixed
    steps) and the early-termination transmittance ``early_stop_eps`` -- so a fused marcher
    (framework/kernels/) places the sampler's samples; ``last_update_step`` the training step of
    the last refresh (None before the first).
    """

    res: int
    aabb: torch.Tensor
    occupied: torch.Tensor
    step_size: float
    cone_angle: float
    early_stop_eps: float
    last_update_step: Optional[int]

    @abstractmethod
    def occupied_cell_centers(self) -> torch.Tensor:
        """Centres ``[K, 3]`` of the occupied cells."""

    @abstractmethod
    def occupied_box(self) -> Optional[torch.Tensor]:
        """The tightest box ``[6]`` around the occupied cells; None when none is occupied."""

    @abstractmethod
    def occupied_blocks(self, factor: int) -> torch.Tensor:
        """Occupancy ``[(res / factor)^3]`` (bool) of the blocks of ``factor^3`` cells: a fused
        marcher's second DDA level crosses an empty block in one jump."""

    @abstractmethod
    def set_occupied(self, occupied: torch.Tensor) -> None:
        """Replace the grid by a known occupancy ``[res^3]`` (e.g. a visual hull)."""

    @abstractmethod
    def restrict(self, allowed: torch.Tensor) -> None:
        """Never occupy a cell outside ``allowed [res^3]`` again, updates included (training
        with ``train.carve``: the masks' visual hull)."""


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

    def occupancy_grid(self) -> Optional[OccupancyGrid]:
        """The sampler's occupancy grid, or None (uniform sampling has none)."""
        return None


#: how a field turns samples into colour (``Field.shading``); ``splat``: no samples at all,
#: the field's Gaussians are rasterised (:class:`SplatField`)
SHADINGS = ("per_sample", "deferred", "splat")


class Field(nn.Module, ABC):
    """Canonical radiance field: ``forward(x [M,3], dirs [M,3], code [M,C] | None)``
    ``-> (sigma [M], rgb [M,3])``; ``density(x, code)`` returns sigma alone (for occupancy).

    ``shading`` declares how the graph shades it: ``per_sample`` (``forward`` per sample, then
    composite colours) or ``deferred`` (a :class:`DeferredField`: composite features, shade once
    per ray). ``density_depends_on_code`` tells the occupancy update whether the density needs
    one pass per training expression.
    """

    shading: ClassVar[str] = "per_sample"
    density_depends_on_code: bool = False
    #: whether the graph builds the position encoder and the sampler slots for this field (a
    #: splat field has no per-sample queries, so it needs neither: the graph skips them)
    uses_encoder: ClassVar[bool] = True
    uses_sampler: ClassVar[bool] = True

    @abstractmethod
    def forward(self, x: torch.Tensor, dirs: torch.Tensor, code: Optional[torch.Tensor] = None
                ) -> Tuple[torch.Tensor, torch.Tensor]:
        ...

    @abstractmethod
    def density(self, x: torch.Tensor, code: Optional[torch.Tensor] = None) -> torch.Tensor:
        ...

    def after_optimizer_step(self) -> None:
        """Restore invariants an optimiser step may break (a baked field's empty row)."""


class SplitField(Field):
    """A per-sample field in two halves, so a renderer can shade the samples whose geometry its
    early-termination pass already computed (no second encoding), and a baked field can be
    made from it: ``raw_geometry`` (pre-activation density + colour-head features), the
    ``activation`` that maps raw density to sigma, and the shared ``color_head``."""

    #: ``color_head(geo [N, F], dirs [N, 3], code [N, C] | None) -> rgb [N, 3]``
    color_head: nn.Module
    #: name of the density activation (``plugins/fields/heads.py`` ACTIVATIONS)
    activation: str

    @abstractmethod
    def raw_geometry(self, x: torch.Tensor, code: Optional[torch.Tensor] = None
                     ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Raw (pre-activation) density ``[N]`` and the colour head's input ``[N, F]``."""

    @abstractmethod
    def density_activation(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw density -> sigma (the ``activation`` by name)."""

    def geometry(self, x: torch.Tensor, code: Optional[torch.Tensor] = None
                 ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Density ``[N]`` and the colour head's input ``[N, F]``."""
        raw, geo = self.raw_geometry(x, code)
        return self.density_activation(raw), geo

    def color(self, geo: torch.Tensor, dirs: torch.Tensor,
              code: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self.color_head(geo, dirs, code)

    def density(self, x: torch.Tensor, code: Optional[torch.Tensor] = None) -> torch.Tensor:
        return self.geometry(x, code)[0]

    def forward(self, x: torch.Tensor, dirs: torch.Tensor, code: Optional[torch.Tensor] = None
                ) -> Tuple[torch.Tensor, torch.Tensor]:
        sigma, geo = self.geometry(x, code)
        return sigma, self.color(geo, dirs, code)


@dataclass(frozen=True)
class SparseGrid:
    """A deferred field's storage as a fused marcher reads it (framework/geometry/grid.py):
    ``index [(res+1)^3]`` int32 vertex -> row, ``density [V]`` raw densities and ``features
    [V, F]`` (row 0 the empty row), over ``aabb [6]``; ``activation`` names the density
    activation (``trunc_exp`` or ``softplus``)."""

    aabb: torch.Tensor
    res: int
    index: torch.Tensor
    density: torch.Tensor
    features: torch.Tensor
    activation: str


class DeferredField(Field):
    """Deferred shading (a baked grid): ``lookup(x) -> (sigma [N], features [N, F])`` per
    sample; the graph composites the features like colour and calls ``shade(features [R, F],
    dirs [R, 3], code [R, C] | None) -> rgb [R, 3]`` once per ray. ``sparse_grid()`` exposes the
    storage to a fused marcher (None: the renderer samples through ``lookup``)."""

    shading: ClassVar[str] = "deferred"

    def sparse_grid(self) -> Optional[SparseGrid]:
        return None

    @classmethod
    def create_from(cls, teacher: "SplitField", aabb: torch.Tensor, code_dim: int,
                    resolution: int, vertices: torch.Tensor) -> "DeferredField":
        """A field filled from a trained ``teacher`` at the lattice ``vertices`` of a
        ``resolution^3`` grid over ``aabb``: what ``task=bake`` writes (``bake.field``)."""
        raise NotImplementedError(f"{cls.__name__} cannot be baked into")

    @abstractmethod
    def lookup(self, x: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        ...

    @abstractmethod
    def shade(self, features: torch.Tensor, dirs: torch.Tensor,
              code: Optional[torch.Tensor] = None) -> torch.Tensor:
        ...


class RadianceBackend(ABC):
    """Evaluates the graph's model outside torch (ONNX Runtime, framework/inference/
    onnx_export.py); sampler and compositor stay torch. Stateless per call: the frame's work
    comes from ``frame_state(code [C] | None)`` and is passed back in."""

    code_dim: int

    @abstractmethod
    def frame_state(self, code: Optional[torch.Tensor]) -> Any:
        ...

    @abstractmethod
    def radiance(self, x: torch.Tensor, dirs: torch.Tensor, codes: Optional[torch.Tensor],
                 state: Any) -> Tuple[torch.Tensor, torch.Tensor]:
        ...

    @abstractmethod
    def density(self, x: torch.Tensor, codes: Optional[torch.Tensor], state: Any
                ) -> torch.Tensor:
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

    def fit(self, track, intrinsics=None) -> Optional[Any]:
        """Fit the whole clip at once (``threedmm``: shared identity, smooth poses), returning
        an object with ``face_model`` and ``observations``; None (the default): the estimator
        works frame by frame, and preprocessing calls ``estimate`` per frame."""
        return None

    @abstractmethod
    def intrinsics(self, image_size: tuple) -> "np.ndarray":
        """The source camera's ``K [3, 3]`` for frames of ``image_size (H, W)``: the configured
        intrinsics, or derived from the configured field of view."""


class Refiner(nn.Module, ABC):
    """Per-frame corrections of the training clip, learnt jointly with the field: what the
    tracker got wrong about each frame (its camera, its expression code) and what the frame
    itself got wrong (exposure, white balance). Training only: held-out and live frames use
    the tracker's cameras and codes, and every correction is zero-mean over the clip, so "no
    correction" *is* the clip's mean appearance and head frame, and inference needs nothing.

    Built as ``cls(cfg, frames=<train frames>, code_dim=C)``; ``frame [R]`` indexes the
    train split.
    """

    @abstractmethod
    def cameras(self, frame: torch.Tensor, camera_to_head: torch.Tensor) -> torch.Tensor:
        """Corrected ``camera_to_head [R, 4, 4]`` of each ray's frame."""

    @abstractmethod
    def codes(self, frame: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """Corrected (normalised) codes ``[R, C]``."""

    @abstractmethod
    def appearance(self, frame: torch.Tensor, rgb: torch.Tensor, opacity: torch.Tensor,
                   background: torch.Tensor) -> torch.Tensor:
        """Each frame's appearance applied to the avatar's pixels ``rgb [R, 3]`` (composited
        over ``background`` with ``opacity [R]``); the background itself is not changed."""

    @abstractmethod
    def prior_loss(self) -> torch.Tensor:
        """The corrections' priors (towards the tracker, towards the mean appearance)."""

    @abstractmethod
    def param_groups(self, lr: float) -> List[Dict[str, Any]]:
        """Optimiser groups with the refiner's own learning rates (none: nothing learns); a
        group's ``start_step`` is the training step from which it learns."""

    #: whether it learns any correction (False for the no-op refiner): only an avatar trained
    #: with corrections gets the test-time fit's scores.
    corrects: ClassVar[bool] = True

    def summary(self) -> Dict[str, Any]:
        """Per-frame corrections for the user (plots, metrics): name -> array [F, ...]."""
        return {}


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


@dataclass
class Splats:
    """One frame's Gaussians in the head frame: ``means [N, 3]``, ``rotations [N, 3, 3]``,
    ``scales [N, 3]`` (standard deviations, metres), ``opacities [N]`` in (0, 1) and colour as
    spherical-harmonic coefficients ``sh [N, K, 3]`` (K = 1 or 4: degree 0 or 1)."""

    means: torch.Tensor
    rotations: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    sh: torch.Tensor

    def __len__(self) -> int:
        return self.means.shape[0]


@dataclass
class BoundSplats:
    """A splat field's Gaussians before a frame places them, in the one binding rule a
    receiver implements (framework/inference/web/page/splats.js): splat ``i`` with
    ``triangle[i] = t >= 0`` has its mean and rotation in triangle ``t``'s frame of the face
    mesh ``mesh_base [V, 3] + code . mesh_basis [C, V, 3]`` (``triangles [T, 3]``; the frame's
    origin is the centroid, its columns the first edge, the in-plane normal to it and the face
    normal): ``mean = origin + frame @ means[i]``, ``rotation = frame @ R(quats[i])``; a free
    splat (``triangle -1``) has head-frame ``means[i]`` moved by the deformer and its rotation
    ``R(quats[i])``. ``quats [N, 4]`` are unit (w, x, y, z), ``scales [N, 3]`` standard
    deviations, ``opacities [N]`` in (0, 1), ``sh [N, K, 3]`` as :class:`Splats`."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    sh: torch.Tensor
    triangle: torch.Tensor
    triangles: torch.Tensor
    mesh_base: torch.Tensor
    mesh_basis: torch.Tensor

    def __len__(self) -> int:
        return self.means.shape[0]


@dataclass
class SplatEvidence:
    """What a splat field is initialised from (framework/training/splat_init.py): points
    inside the masks' visual hull ``[P, 3]`` (``surface [P]``: those on its surface) and
    ``color_at(points [Q, 3]) -> [Q, 3]`` (the photographed colour there); the clip's face
    mesh when it has one, as a function of the normalised code: vertices ``mesh_base [V, 3] +
    code . mesh_basis [C, V, 3]`` and ``triangles [T, 3]`` (None without a mesh)."""

    points: torch.Tensor
    surface: torch.Tensor
    color_at: Callable[[torch.Tensor], torch.Tensor]
    cell_size: float
    mesh_base: Optional[torch.Tensor] = None
    mesh_basis: Optional[torch.Tensor] = None
    triangles: Optional[torch.Tensor] = None


class SplatField(Field):
    """A field of 3-D Gaussians, rasterised rather than sampled (``shading = "splat"``): the
    graph asks it for one frame's :class:`Splats` (``splats(code, deform)``; ``deform`` moves
    the points the field does not bind itself, None when rigid) and the renderer splats them
    (framework/rendering/splatting.py). Training initialises it from the data
    (``initialise``), gives it per-parameter learning rates (``param_groups``), adds its
    ``regularisers()`` and, after each step, lets it grow and prune (``densify``, told the
    step's screen-space gradients through ``observe``)."""

    shading: ClassVar[str] = "splat"
    uses_encoder: ClassVar[bool] = False
    uses_sampler: ClassVar[bool] = False

    def forward(self, x, dirs, code=None):
        raise NotImplementedError("a splat field is rasterised, not sampled per point")

    def density(self, x, code=None):
        raise NotImplementedError("a splat field is rasterised, not sampled per point")

    @abstractmethod
    def initialise(self, evidence: SplatEvidence) -> None:
        ...

    @abstractmethod
    def splats(self, code: Optional[torch.Tensor],
               deform: Optional[Callable[[torch.Tensor], torch.Tensor]]) -> Splats:
        ...

    @abstractmethod
    def param_groups(self) -> List[Dict[str, Any]]:
        ...

    @property
    @abstractmethod
    def max_splats(self) -> int:
        """The hard cap on the splat count (a renderer refuses more before it allocates)."""

    def regularisers(self) -> Dict[str, torch.Tensor]:
        """Already-weighted loss terms on the field's own parameters."""
        return {}

    def observe(self, means2d_grad: torch.Tensor, visible: torch.Tensor, size: int) -> None:
        """One view's gradient of the loss at each splat's pixel centre ``[N, 2]`` (a view of
        ``size`` pixels on its longer side), for densification; ``visible [N]`` bool."""

    def densify(self, step: int, optimizer: torch.optim.Optimizer) -> bool:
        """Clone, split and prune after the optimiser step of ``step``; True when the splat
        count changed (the optimiser's state was resized to match)."""
        return False

    @abstractmethod
    def bound_splats(self) -> "BoundSplats":
        """The field's Gaussians in their canonical form (:class:`BoundSplats`): what a
        receiver needs to place them for any code itself (the web package, issue 29)."""


#: the base class every registered component of a kind must subclass (checked by register())
KIND_BASES = {"encoder": Encoder, "deformer": Deformer, "sampler": Sampler, "field": Field,
              "pose": PoseEstimator, "refiner": Refiner, "task": Task}
