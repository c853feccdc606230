"""What a scene needs, and a recommended preset that models only that (``task=analyze``).

On a dataset and optionally a trained avatar:

* **Occupancy**: the share of the scene box the head occupies in the head frame: the visual hull
  carved from the training masks (``framework/geometry/carving.py``, an upper bound), and, with a
  checkpoint, its learned occupancy grid. An occupancy grid skips the rest of the box: below
  ``occupancy_below`` the occupancy sampler is recommended, else uniform sampling.
* **Deformation**, from the face model: each landmark's displacement over the clip is the
  expression basis times the clip's codes (relative to the clip's mean code), in mm. Nothing
  moving more than ``motion_mm``: ``deformer=none``. Otherwise ``dq_grid`` with the coarsest
  node lattice whose interpolated node displacements reproduce each landmark's motion within
  ``motion_mm`` RMS (a least-squares fit over the clip: what a lattice can represent there);
  if none up to ``max_node_resolution`` nodes per side can, the per-sample ``offset`` MLP. The
  box of the moving landmarks (grown by a node spacing) is where nodes are needed: the preset
  passes it as ``deformer.region``, so nodes exist and the blend is computed only there.
* **Detail**: how many pixels the scene box spans in the training views (focal length x box
  side / camera distance, median over frames). A grid finer than two cells per pixel cannot be
  supervised by these images, so when the hash encoder's finest level is finer than that, the
  preset drops the levels above it (same growth factor per level): fewer levels, less encoding
  per sample.
* **Expression codes**: each dimension's largest effect on any landmark over the clip (its code
  range times its basis' largest landmark displacement), in mm; dimensions below ``code_mm``
  never visibly vary and could be dropped (reported; the model keeps the dataset's code size).

Writes ``analysis.json`` and ``preset/recommended.yaml`` (``# @package _global_``: the budgets of
``base_preset`` with the recommended components), which runs with
``python -m framework.run --config-dir <this run dir> preset=recommended`` (printed).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from framework.core.errors import InputError
from framework.core.ranges import Rule, at_least, check_ranges, within
from framework.core.registry import ComponentConfig


@dataclass
class AnalysisOptions(ComponentConfig):
    """``task=analyze``'s options (``task.*``)."""

    #: dataset to analyse; null: ``train.dataset``.
    dataset: Optional[str] = None
    #: voxels per side of the space-carving grid.
    resolution: int = 64
    #: share of the views that may see a voxel outside the mask before it is carved.
    tolerance: float = 0.05
    #: a landmark moving less than this (mm) is still.
    motion_mm: float = 1.0
    #: a code dimension whose largest effect is below this (mm) never visibly varies.
    code_mm: float = 0.5
    #: above this many nodes per side a lattice is too costly: offset instead.
    max_node_resolution: int = 24
    #: recommend the occupancy sampler when the head fills less than this share of the box.
    occupancy_below: float = 0.8
    #: the preset (conf/preset) whose budgets the recommended preset keeps.
    base_preset: str = "balanced"

    def __post_init__(self) -> None:
        check_ranges("task", self, resolution=at_least(4),
                     tolerance=Rule(lambda v: 0 <= v < 1, "in [0, 1)"), motion_mm=at_least(0),
                     code_mm=at_least(0), max_node_resolution=at_least(2),
                     occupancy_below=within(0, 1, low_open=True))


@dataclass
class Recommendation:
    deformer: str
    sampler: str
    node_resolution: Optional[int]
    reasons: List[str]
    #: the box of the moving part (dq_grid's ``region``): nodes and blending only there
    node_region: Optional[List[float]] = None
    #: hash levels and finest resolution sized to the images' detail (None: keep the encoder)
    hash_levels: Optional[Tuple[int, int]] = None

    def yaml(self, source: str, base_preset: str) -> str:
        """The preset: ``base_preset``'s budgets with the recommended components."""
        lines = ["# @package _global_",
                 f"# Recommended by task=analyze for {source} ({time.strftime('%Y-%m-%d')}):"]
        lines += [f"#   {r}" for r in self.reasons]
        lines += ["defaults:", f"  - {base_preset}", f"  - override /deformer: {self.deformer}",
                  f"  - override /sampler: {self.sampler}"]
        if self.hash_levels is not None:
            lines += ["  - override /encoder: hash"]
        lines += ["  - _self_"]
        if self.hash_levels is not None:
            lines += ["encoder:", f"  num_levels: {self.hash_levels[0]}",
                      f"  max_resolution: {self.hash_levels[1]}"]
        if self.node_resolution is not None:
            lines += ["deformer:", f"  resolution: {self.node_resolution}"]
            if self.node_region is not None:
                lines += [f"  region: [{', '.join(f'{v:.4f}' for v in self.node_region)}]"]
        return "\n".join(lines) + "\n"


def occupancy_analysis(dataset, resolution: int, tolerance: float,
                       avatar=None) -> Dict[str, Any]:
    from framework.geometry.carving import carve

    hull = carve(dataset, resolution, tolerance=tolerance)
    out = {"occupied_fraction_hull": float(hull.double().mean()), "carving_resolution": resolution}
    occupancy = avatar.graph.occupancy_grid() if avatar is not None else None
    if occupancy is not None:
        out["occupied_fraction_checkpoint"] = float(occupancy.occupied.float().mean())
    return out


def motion_analysis(dataset, motion_mm: float, code_mm: float,
                    max_node_resolution: int) -> Dict[str, Any]:
    """Per-landmark motion and per-code effect from the face model and the clip's codes."""
    from framework.data.face_model import FaceModel

    if dataset.face_model_path is None:
        raise InputError(f"{dataset.root}: the dataset has no face model; the deformation "
                         "analysis needs one (preprocess writes it)")
    model = FaceModel.load(dataset.face_model_path)
    codes = dataset.expressions("train").astype(np.float64)
    if codes.shape[1] != model.expression_dim:
        raise InputError(f"{dataset.root}: codes have {codes.shape[1]} channels, the face model "
                         f"{model.expression_dim}")
    basis = model.expression_basis  # [C, L, 3] metres per unit code
    shift = np.tensordot(codes - codes.mean(0), basis, 1)  # [F, L, 3]
    motion = 1000.0 * np.linalg.norm(shift, axis=-1).max(0)  # [L] mm from the mean position
    per_code = 1000.0 * np.ptp(codes, axis=0) * np.linalg.norm(basis, axis=-1).max(1)  # [C] mm
    moving = motion > motion_mm
    neutral = model.shape(codes.mean(0))  # [L, 3] the clip's mean shape
    box = np.asarray(dataset.scene_aabb, np.float64)
    out: Dict[str, Any] = {
        "landmarks": int(len(motion)), "max_motion_mm": float(motion.max()),
        "p95_motion_mm": float(np.percentile(motion, 95)),
        "moving_fraction": float(moving.mean()), "motion_threshold_mm": motion_mm,
        "code_effect_mm": per_code.tolist(),
        "droppable_code_dims": [int(c) for c in np.flatnonzero(per_code < code_mm)],
        "effective_code_dim": int((per_code >= code_mm).sum())}
    if moving.any():
        resolution, error = lattice_resolution(neutral, shift, box, motion_mm,
                                               max_node_resolution)
        spacing = float((box[3:] - box[:3]).max()) / (resolution - 1)
        lo, hi = neutral[moving].min(0) - spacing, neutral[moving].max(0) + spacing
        region = np.clip(np.concatenate([lo, hi]), np.r_[box[:3], box[:3]], np.r_[box[3:], box[3:]])
        out.update({"node_resolution_needed": resolution, "lattice_rms_error_mm": error,
                    "max_node_resolution": max_node_resolution,
                    "moving_region_aabb": region.tolist(),
                    "moving_region_share": float(np.prod(np.maximum(region[3:] - region[:3], 0))
                                                 / np.prod(box[3:] - box[:3]))})
    return out


def lattice_weights(points: np.ndarray, box: np.ndarray, resolution: int) -> np.ndarray:
    """Trilinear weights ``[P, nodes]`` of points on a lattice over ``box`` with ``resolution``
    nodes along its longest side (the same spacing on every axis, like ``dq_grid``)."""
    spacing = float((box[3:] - box[:3]).max()) / (resolution - 1)
    dims = np.maximum(np.ceil((box[3:] - box[:3]) / spacing - 1e-9).astype(int) + 1, 2)
    u = np.clip((points - box[:3]) / spacing, 0, dims - 1 - 1e-9)
    base, frac = np.floor(u).astype(int), u - np.floor(u)
    weights = np.zeros((len(points), int(np.prod(dims))))
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner)
        index = np.ravel_multi_index((base + c).T, dims)
        w = np.prod(np.where(c, frac, 1 - frac), axis=1)
        np.add.at(weights, (np.arange(len(points)), index), w)
    return weights


def lattice_resolution(points: np.ndarray, shift: np.ndarray, box: np.ndarray, tolerance_mm: float,
                       max_resolution: int) -> "tuple[int, float]":
    """The coarsest node lattice (nodes along the longest side) whose interpolated node
    displacements reproduce every landmark's displacements ``shift [F, L, 3]`` within
    ``tolerance_mm`` (RMS over the frames; least squares over all frames at once: what a node
    lattice can represent at the landmarks); ``max_resolution + 1`` if none up to ``max_resolution`` can."""
    target = shift.transpose(1, 0, 2).reshape(shift.shape[1], -1)  # [L, F * 3]
    error = math.inf
    for resolution in range(2, max_resolution + 1):
        W = lattice_weights(points, box, resolution)
        fit = W @ np.linalg.lstsq(W, target, rcond=None)[0]
        residual = (fit - target).reshape(len(points), -1, 3)
        error = 1000.0 * float(np.sqrt(np.mean(np.sum(residual ** 2, axis=-1), axis=1)).max())
        if error <= tolerance_mm:
            return resolution, error
    return max_resolution + 1, error


def detail_analysis(dataset, levels: List[int]) -> Dict[str, Any]:
    """Pixels across the scene box in the training views, and which of a multiresolution
    encoder's ``levels`` (cells per box side, coarse to fine) they can supervise."""
    box = np.asarray(dataset.scene_aabb, np.float64)
    centre, side = (box[:3] + box[3:]) / 2, float((box[3:] - box[:3]).max())
    K, cameras = dataset.intrinsics("train"), dataset.cameras("train")
    distance = np.linalg.norm(cameras[:, :3, 3] - centre, axis=1)
    pixels = float(np.median(K[:, 0, 0] * side / np.maximum(distance, 1e-9)))
    levels = [int(r) for r in levels]
    finest = max(levels[0] + 1, math.ceil(2 * pixels))  # two cells per pixel
    kept = [r for r in levels if r <= finest]
    out = {"pixels_across_box": pixels, "finest_supervised_resolution": finest,
           "hash_levels_default": levels}
    if len(kept) < len(levels):
        # the kept levels keep the default's growth factor; the cap is the next level above the
        # finest supervised one, so one level still resolves a pixel
        n = min(len(levels), len(kept) + 1)
        out["hash_levels_recommended"] = [n, levels[n - 1]]
    return out


def recommend(occupancy: Dict[str, Any], motion: Dict[str, Any],
              occupancy_below: float, detail: Optional[Dict[str, Any]] = None) -> Recommendation:
    reasons = []
    # both overestimate (the hull its concavities, an early grid its floaters): take the tighter
    fraction = min(occupancy["occupied_fraction_hull"],
                   occupancy.get("occupied_fraction_checkpoint", math.inf))
    if fraction < occupancy_below:
        sampler = "occupancy"
        reasons.append(f"the head fills {100 * fraction:.0f}% of the scene box: an occupancy "
                       f"grid skips the other {100 * (1 - fraction):.0f}%")
    else:
        sampler = "uniform"
        reasons.append(f"the head fills {100 * fraction:.0f}% of the box: an occupancy grid "
                       "would skip little")
    resolution = None
    if motion["max_motion_mm"] <= motion["motion_threshold_mm"]:
        deformer = "none"
        reasons.append(f"no landmark moves more than {motion['motion_threshold_mm']:g} mm "
                       f"(max {motion['max_motion_mm']:.2f} mm): a rigid model suffices")
    elif motion["node_resolution_needed"] > motion["max_node_resolution"]:
        deformer = "offset"
        reasons.append(f"no node lattice up to {motion['max_node_resolution']} nodes per side "
                       f"reproduces the landmark motion within {motion['motion_threshold_mm']:g}"
                       f" mm RMS ({motion['lattice_rms_error_mm']:.1f} mm at the finest): a "
                       "per-sample offset MLP")
    else:
        deformer = "dq_grid"
        resolution = motion["node_resolution_needed"]
        reasons.append(f"{100 * motion['moving_fraction']:.0f}% of the landmarks move (up to "
                       f"{motion['max_motion_mm']:.1f} mm); {resolution} nodes per side "
                       f"reproduce it within {motion['lattice_rms_error_mm']:.2f} mm; nodes "
                       f"are needed in {100 * motion['moving_region_share']:.0f}% of the box")
    if motion["droppable_code_dims"]:
        reasons.append(f"code dims {motion['droppable_code_dims']} move no landmark by "
                       "more than the threshold: they could be dropped")
    # a node lattice was recommended (it alone has a resolution): its nodes keep to the region
    region = motion.get("moving_region_aabb") if resolution is not None else None
    hash_levels = None
    if detail and "hash_levels_recommended" in detail:
        hash_levels = tuple(detail["hash_levels_recommended"])
        reasons.append(f"the box spans {detail['pixels_across_box']:.0f} pixels in the training "
                       f"views: hash levels finer than {detail['finest_supervised_resolution']} "
                       f"cells are unsupervised; {hash_levels[0]} levels up to {hash_levels[1]} "
                       f"instead of {len(detail['hash_levels_default'])} up to "
                       f"{detail['hash_levels_default'][-1]}")
    return Recommendation(deformer, sampler, resolution, reasons, region, hash_levels)
