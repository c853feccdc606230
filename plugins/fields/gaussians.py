"""The head as 3-D Gaussians (``field=gaussians``): splats bound to the clip's face mesh, plus
free splats for what the mesh does not cover, rasterised instead of ray-marched.

Why: a Gaussian costs no MLP per sample; a view is a projection, a sort and a blend of the
few splats each pixel sees (framework/kernels/splat_warp.py), so a 224^2 view takes
milliseconds on two CPU cores where the volumetric field takes 150 ms, and training runs many
more steps in the same budget.

**Bound splats** (GaussianAvatars' binding): each lives in the local frame of one triangle of
MediaPipe's canonical mesh (the clip's face model: its vertices for each frame's code), its
mean and rotation relative to the triangle's centroid and orientation (``e1`` along the first
edge, ``n`` the normal), so it follows the fitted face's pose and expression with no network.
Offsets and scales are in metres, not in units of the triangle's size: the mesh's triangles
barely change size with expression, and one unit for every splat lets one learning rate serve
them all. **Free splats** start inside the masks' visual hull (hair, ears, neck, a mouth
interior) and the graph's deformer moves their means (``dq_grid``'s and ``offset``'s warp
applied to the point; a rigid deformer leaves them). A dataset without a mesh (the synthetic
head) gets free splats only.

Densification and pruning as 3DGS: every ``densify_every`` steps in ``[densify_from,
densify_until)``, splats whose mean screen-space gradient exceeds ``densify_grad`` are cloned
(small) or split in two (large, scales / 1.6); faint ones (opacity < ``prune_opacity``) and
huge ones are removed; the count never exceeds ``max_gaussians`` (the strongest gradients
win). Children inherit their parent's triangle.

Colour is spherical harmonics of degree ``sh_degree`` (0: one colour per splat, the safe
choice for sides the webcam never saw; 1: a linear view dependence).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional

import torch
import torch.nn.functional as F
from kornia.geometry.conversions import quaternion_to_rotation_matrix
from torch import nn

from framework.core.contracts import BoundSplats, SplatEvidence, SplatField, Splats
from framework.core.errors import ConfigError
from framework.core.ranges import above, at_least, check_ranges, one_of, within
from framework.core.registry import ComponentConfig, register
from framework.rendering.splatting import SH_C0

#: the largest ``max_gaussians`` a config may ask for (~240 bytes each with Adam's moments)
MAX_GAUSSIANS_LIMIT = 4_000_000
#: the rows each splat parameter has per splat, by name (for resizing and checkpoints)
_PARAMETERS = ("means", "quats", "log_scales", "opacity_logits", "sh_dc", "sh_rest")


def triangle_frames(vertices: torch.Tensor, triangles: torch.Tensor):
    """Each triangle's centroid ``[T, 3]`` and orientation ``[T, 3, 3]`` (columns: first edge,
    in-plane normal to it, the face normal)."""
    v = vertices[triangles]  # [T, 3, 3]
    e1 = F.normalize(v[:, 1] - v[:, 0], dim=-1)
    n = F.normalize(torch.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], dim=-1), dim=-1)
    e2 = torch.cross(n, e1, dim=-1)
    return v.mean(1), torch.stack([e1, e2, n], dim=-1)


@register("field", "gaussians")
class GaussianField(SplatField):
    """Mesh-bound and free 3-D Gaussians with spherical-harmonic colour."""

    @dataclass
    class Config(ComponentConfig):
        #: the hard cap on the splat count (densification never exceeds it)
        max_gaussians: int = 60000
        #: splats per face-mesh triangle at the start, on average (spread by area; 0: no
        #: bound splats)
        per_triangle: int = 4
        #: free splats drawn inside the visual hull at the start
        free_gaussians: int = 6000
        #: where in the hull: ``surface`` (its cells next to empty ones: what a camera can
        #: see) or ``volume`` (all of it)
        free_init: str = "surface"
        #: spherical-harmonic degree of the colour: 0 (one colour per splat) by measurement
        #: on the synthetic head at 1500 steps, held-out / novel views 32.14 / 23.04 dB at
        #: degree 1 against 32.72 / 23.64 at 0 (a monocular clip's view dependence does not
        #: generalise to the other seats)
        sh_degree: int = 0
        #: the starting opacity of every splat
        init_opacity: float = 0.3
        #: Adam learning rates per parameter (3DGS's, for a head-sized scene)
        lr_means: float = 2e-4
        #: Adam's learning rate of the log-scales
        lr_scales: float = 5e-3
        #: Adam's learning rate of the rotations (quaternions)
        lr_quats: float = 1e-3
        #: Adam's learning rate of the opacity logits
        lr_opacity: float = 5e-2
        #: Adam's learning rate of the base (degree-0) colour
        lr_sh: float = 2.5e-3
        #: the view-dependent SH coefficients learn this much slower than the base colour
        sh_rest_lr_ratio: float = 0.05
        #: training steps between densifications
        densify_every: int = 100
        #: the first step that densifies (the splats settle before)
        densify_from: int = 300
        #: no densification from this step on (the count stays)
        densify_until: int = 6000
        #: mean screen-space gradient (NDC units, as 3DGS) above which a splat is densified
        densify_grad: float = 2e-4
        #: splats larger than this (m, largest axis) are split, smaller ones cloned
        split_scale: float = 0.004
        #: splats fainter than this are pruned
        prune_opacity: float = 0.005
        #: prune free splats that no training pixel ever blended (after ``densify_from``):
        #: they change no training view, and from the other seats they are the floaters
        #: behind and beside the head that a frontal clip never saw (bound splats stay: they
        #: are the face model's surface)
        prune_unseen: bool = True
        #: splats larger than this (m) are pruned
        prune_scale: float = 0.08
        #: weight of the penalty on scales above ``scale_limit`` (m)
        scale_reg: float = 1.0
        #: the scale (m) above which ``scale_reg`` penalises
        scale_limit: float = 0.02
        #: weight of the penalty on a bound splat's distance to its triangle beyond
        #: ``binding_limit`` (m): it stays on the face it follows
        binding_reg: float = 1.0
        #: the distance (m) from its triangle beyond which ``binding_reg`` penalises
        binding_limit: float = 0.004

        def __post_init__(self):
            check_ranges("field", self, max_gaussians=within(1, MAX_GAUSSIANS_LIMIT),
                         per_triangle=at_least(0), free_gaussians=at_least(0),
                         sh_degree=one_of((0, 1)), free_init=one_of(("surface", "volume")), init_opacity=within(0, 1, low_open=True),
                         lr_means=above(0), lr_scales=above(0), lr_quats=above(0),
                         lr_opacity=above(0), lr_sh=above(0), sh_rest_lr_ratio=at_least(0),
                         densify_every=at_least(1), densify_from=at_least(0),
                         densify_until=at_least(0), densify_grad=above(0),
                         split_scale=above(0), prune_opacity=within(0, 1),
                         prune_scale=above(0), scale_reg=at_least(0), scale_limit=above(0),
                         binding_reg=at_least(0), binding_limit=above(0))

    def __init__(self, cfg: Config, pos_encoder: Any, aabb, code_dim: int = 0):
        super().__init__()
        if pos_encoder is not None:
            raise ConfigError("field gaussians uses no position encoder")  # the graph's bug
        self.cfg, self.code_dim = cfg, code_dim
        k = (cfg.sh_degree + 1) ** 2
        self.means = nn.Parameter(torch.zeros(0, 3))
        self.quats = nn.Parameter(torch.zeros(0, 4))
        self.log_scales = nn.Parameter(torch.zeros(0, 3))
        self.opacity_logits = nn.Parameter(torch.zeros(0))
        self.sh_dc = nn.Parameter(torch.zeros(0, 1, 3))
        self.sh_rest = nn.Parameter(torch.zeros(0, k - 1, 3))
        #: each splat's triangle (-1: free)
        self.register_buffer("triangle", torch.zeros(0, dtype=torch.long))
        self.register_buffer("mesh_base", torch.zeros(0, 3))
        self.register_buffer("mesh_basis", torch.zeros(code_dim, 0, 3))
        self.register_buffer("triangles", torch.zeros(0, 3, dtype=torch.long))
        # densification statistics since the last densification (checkpointed: exact resume)
        self.register_buffer("grad_sum", torch.zeros(0))
        self.register_buffer("grad_count", torch.zeros(0))
        #: whether a training view's loss ever reached the splat (a gradient at its centre)
        self.register_buffer("seen", torch.zeros(0, dtype=torch.bool))

    # -- state: every tensor takes the shape of the state it loads (the count is learned)
    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name, tensor in list(self._parameters.items()) + list(self._buffers.items()):
            key = prefix + name
            if tensor is not None and key in state_dict and \
                    state_dict[key].ndim == tensor.ndim:
                tensor.data = tensor.data.new_empty(state_dict[key].shape)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._check_state()

    def _check_state(self) -> None:
        """One splat count for every per-splat tensor, triangles that exist, a mesh basis
        for the code: a damaged or hand-edited checkpoint is refused here, in one line, not
        deep inside a render (ValueError: ``checkpoint.load_state`` names the file)."""
        n, k = len(self.means), (self.cfg.sh_degree + 1) ** 2
        shapes = {"means": (n, 3), "quats": (n, 4), "log_scales": (n, 3),
                  "opacity_logits": (n,), "sh_dc": (n, 1, 3), "sh_rest": (n, k - 1, 3),
                  "triangle": (n,), "grad_sum": (n,), "grad_count": (n,), "seen": (n,)}
        for name, shape in shapes.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"the splat tensor '{name}' is "
                                 f"{list(getattr(self, name).shape)}, not {list(shape)} for "
                                 f"{n} splats")
        if n > self.cfg.max_gaussians:
            raise ValueError(f"{n} splats exceed field.max_gaussians={self.cfg.max_gaussians}")
        V, T = len(self.mesh_base), len(self.triangles)
        if tuple(self.mesh_basis.shape) != (self.code_dim, V, 3):
            raise ValueError(f"the splat tensor 'mesh_basis' is {list(self.mesh_basis.shape)}, "
                             f"not [{self.code_dim}, {V}, 3]")
        if T and (int(self.triangles.min()) < 0 or int(self.triangles.max()) >= V):
            raise ValueError(f"the splat tensor 'triangles' indexes vertices outside [0, {V})")
        if n and (int(self.triangle.min()) < -1 or int(self.triangle.max()) >= T):
            raise ValueError(f"the splat tensor 'triangle' binds splats to triangles outside "
                             f"[-1, {T})")

    def __len__(self) -> int:
        return self.means.shape[0]

    @property
    def max_splats(self) -> int:
        return self.cfg.max_gaussians

    # -- initialisation from the data
    @torch.no_grad()
    def initialise(self, evidence: SplatEvidence) -> None:
        cfg, device = self.cfg, self.means.device
        means, tri = [], []
        if evidence.triangles is not None and cfg.per_triangle:
            self.mesh_base = evidence.mesh_base.to(device, torch.float32)
            self.mesh_basis = evidence.mesh_basis.to(device, torch.float32)
            self.triangles = evidence.triangles.to(device, torch.long)
            # per_triangle splats per triangle on average, spread by area (uniform density)
            v = self.mesh_base[self.triangles]
            area = torch.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], dim=-1).norm(dim=-1)
            tri = torch.multinomial(area + 1e-12, cfg.per_triangle * len(self.triangles),
                                    replacement=True)
            # a uniform point of each triangle, as an offset in its frame
            uv = torch.rand(len(tri), 2, device=device)
            flip = uv.sum(1) > 1
            uv[flip] = 1 - uv[flip]
            v = self.mesh_base[self.triangles[tri]]
            points = v[:, 0] + uv[:, :1] * (v[:, 1] - v[:, 0]) + uv[:, 1:] * (v[:, 2] - v[:, 0])
            origin, frame = triangle_frames(self.mesh_base, self.triangles)
            local = ((points - origin[tri])[:, None, :] @ frame[tri])[:, 0]
            means.append((local, points, tri))
        n_free = min(cfg.free_gaussians, cfg.max_gaussians - sum(len(m[0]) for m in means))
        pool = evidence.points[evidence.surface] if cfg.free_init == "surface" and \
            bool(evidence.surface.any()) else evidence.points
        if n_free > 0 and len(pool):
            pick = torch.randint(len(pool), (n_free,))
            points = pool[pick].to(device, torch.float32)
            points = points + (torch.rand_like(points) - 0.5) * evidence.cell_size
            means.append((points, points, torch.full((n_free,), -1, device=device)))
        if not means:
            raise ConfigError("field gaussians: nothing to initialise from (no face mesh and "
                              "no visual hull, or per_triangle=0 and free_gaussians=0)")
        local = torch.cat([m[0] for m in means])[:cfg.max_gaussians]
        world = torch.cat([m[1] for m in means])[:cfg.max_gaussians]
        self.triangle = torch.cat([m[2] for m in means])[:cfg.max_gaussians].long()
        n = len(local)
        # every splat starts at 2 mm, the mesh's detail (free ones 0.6 hull cells wide scored
        # 0.5 dB lower held out on the synthetic head at 1500 steps)
        size = torch.full((n,), 0.002, device=device)
        color = evidence.color_at(world).to(device).clamp(0.02, 0.98)
        dc = ((color - 0.5) / SH_C0)[:, None, :]
        quats = torch.zeros(n, 4, device=device)
        quats[:, 0] = 1
        self.seen = torch.zeros(n, dtype=torch.bool, device=device)
        self._set(means=local, quats=quats,
                  log_scales=size.log()[:, None].expand(n, 3).clone(),
                  opacity_logits=torch.full((n,), math.log(cfg.init_opacity /
                                                           (1 - cfg.init_opacity)),
                                            device=device), sh_dc=dc,
                  sh_rest=torch.zeros(n, (cfg.sh_degree + 1) ** 2 - 1, 3, device=device))

    def _set(self, **values: torch.Tensor) -> None:
        for name, value in values.items():
            param = getattr(self, name)
            param.data = value.contiguous()
            param.grad = None  # of the old rows
        n = self.means.shape[0]
        self.grad_sum = self.means.new_zeros(n)
        self.grad_count = self.means.new_zeros(n)

    # -- one frame's splats
    def mesh_vertices(self, code: Optional[torch.Tensor]) -> torch.Tensor:
        """The face mesh's vertices ``[V, 3]`` for a normalised code ``[C]`` (None: the mean)."""
        if code is None or not self.code_dim:
            return self.mesh_base
        return self.mesh_base + torch.tensordot(code.to(self.mesh_basis), self.mesh_basis, 1)

    def splats(self, code: Optional[torch.Tensor],
               deform: Optional[Callable[[torch.Tensor], torch.Tensor]]) -> Splats:
        rotations = quaternion_to_rotation_matrix(F.normalize(self.quats, dim=-1))
        means = self.means
        bound = self.triangle >= 0
        if len(self.triangles) and bool(bound.any()):
            origin, frame = triangle_frames(self.mesh_vertices(code), self.triangles)
            tri = self.triangle.clamp(min=0)
            placed = origin[tri] + (frame[tri] @ means[:, :, None])[:, :, 0]
            means = torch.where(bound[:, None], placed, means)
            rotations = torch.where(bound[:, None, None], frame[tri] @ rotations, rotations)
        if deform is not None:
            free = torch.nonzero(~bound).squeeze(1)
            if len(free):
                means = means.index_copy(0, free, deform(means[free]))
        return Splats(means, rotations, self.log_scales.exp(), torch.sigmoid(self.opacity_logits),
                      torch.cat([self.sh_dc, self.sh_rest], dim=1))

    @torch.no_grad()
    def bound_splats(self) -> BoundSplats:
        return BoundSplats(self.means.detach().clone(), F.normalize(self.quats.detach(), dim=-1),
                           self.log_scales.detach().exp(), torch.sigmoid(self.opacity_logits.detach()),
                           torch.cat([self.sh_dc, self.sh_rest], dim=1).detach(),
                           self.triangle.clone(), self.triangles.clone(), self.mesh_base.clone(),
                           self.mesh_basis.clone())

    # -- training
    def param_groups(self) -> List[Dict[str, Any]]:
        cfg = self.cfg
        return [{"params": [self.means], "lr": cfg.lr_means},
                {"params": [self.quats], "lr": cfg.lr_quats},
                {"params": [self.log_scales], "lr": cfg.lr_scales},
                {"params": [self.opacity_logits], "lr": cfg.lr_opacity},
                {"params": [self.sh_dc], "lr": cfg.lr_sh},
                {"params": [self.sh_rest], "lr": cfg.lr_sh * cfg.sh_rest_lr_ratio}]

    def regularisers(self) -> Dict[str, torch.Tensor]:
        cfg, out = self.cfg, {}
        if not len(self):
            return out
        if cfg.scale_reg:
            out["scale"] = cfg.scale_reg * F.relu(self.log_scales.exp() - cfg.scale_limit
                                                  ).sum(1).mean()
        bound = self.triangle >= 0
        if cfg.binding_reg and bool(bound.any()):
            out["binding"] = cfg.binding_reg * F.relu(
                self.means[bound].norm(dim=1) - cfg.binding_limit).mean()
        return out

    @torch.no_grad()
    def observe(self, means2d_grad: torch.Tensor, visible: torch.Tensor, size: int) -> None:
        if means2d_grad is None or len(means2d_grad) != len(self):
            return
        ndc = means2d_grad.norm(dim=1) * (0.5 * size)  # pixels -> NDC units, as 3DGS
        self.grad_sum += torch.where(visible, ndc, torch.zeros_like(ndc))
        self.grad_count += visible.to(self.grad_count.dtype)
        self.seen |= visible & (ndc > 0)

    @torch.no_grad()
    def densify(self, step: int, optimizer: torch.optim.Optimizer) -> bool:
        cfg = self.cfg
        if not (cfg.densify_from <= step < cfg.densify_until) or step % cfg.densify_every:
            return False
        n = len(self)
        grad = self.grad_sum / self.grad_count.clamp(min=1)
        scale = self.log_scales.exp().amax(1)
        opacity = torch.sigmoid(self.opacity_logits)
        keep = (opacity >= cfg.prune_opacity) & (scale <= cfg.prune_scale)
        if cfg.prune_unseen:  # free splats no training pixel ever blended: hidden floaters
            keep &= self.seen | (self.triangle >= 0)
        grow = keep & (grad >= cfg.densify_grad)
        room = cfg.max_gaussians - int(keep.sum())
        candidates = torch.nonzero(grow).squeeze(1)
        if len(candidates) > max(room, 0):  # the strongest gradients win the room left
            candidates = candidates[torch.argsort(grad[candidates], descending=True)[:max(room, 0)]]
        split = candidates[scale[candidates] > cfg.split_scale]
        clone = candidates[scale[candidates] <= cfg.split_scale]
        # a split splat is replaced by two children drawn from it, each 1/1.6 its size
        keep[split] = False
        rot = quaternion_to_rotation_matrix(F.normalize(self.quats[split], dim=-1))
        offsets = [(rot @ (self.log_scales[split].exp() * torch.randn_like(
            self.log_scales[split]))[:, :, None])[:, :, 0] for _ in range(2)]
        kept = torch.nonzero(keep).squeeze(1)
        sources = torch.cat([kept, clone, split, split])
        if len(sources) == n and bool((sources == torch.arange(n, device=sources.device)).all()):
            self._reset_stats()
            return False
        values = {name: getattr(self, name).detach()[sources] for name in _PARAMETERS}
        first = len(kept) + len(clone)
        if len(split):
            values["means"][first:] += torch.cat(offsets)
            values["log_scales"][first:] -= math.log(1.6)
        _resize_optimizer_state(optimizer, [getattr(self, name) for name in _PARAMETERS],
                                kept, len(sources))
        self.triangle = self.triangle[sources]
        seen = self.seen[sources]  # children of seen splats are seen
        self._set(**values)
        self.seen = seen
        return True

    def _reset_stats(self) -> None:
        self.grad_sum.zero_()
        self.grad_count.zero_()


def _resize_optimizer_state(optimizer: torch.optim.Optimizer, params: List[nn.Parameter],
                            kept: torch.Tensor, n_new: int) -> None:
    """Adam's moments follow the splats: the survivors ``kept`` (the first rows of the new
    order) keep theirs; clones and split children start from zero, as new splats do in 3DGS.
    Called before the parameters are resized, so the moments still match the old rows."""
    for param in params:
        state = optimizer.state.get(param)
        if not state:
            continue
        for key in ("exp_avg", "exp_avg_sq"):
            old = state[key]
            new = old.new_zeros((n_new,) + old.shape[1:])
            new[:len(kept)] = old[kept]
            state[key] = new
