"""A baked avatar's part of a web package: what the page's fragment-shader marcher needs
(framework/inference/web/page/avatar.js), and nothing else.

* the occupancy grid as one bit per cell (little-endian bit order, cell flat ids): the march's
  rule 2 (framework/kernels/march.py); the warp lattice's cells (``inference.warp_grid_res``
  per side over the occupancy grid's box, framework/geometry/warp_lattice.py) the same way:
  the page takes their vertices, as ``WarpLattice`` does;
* the baked grid as the framework stores it, its index as one bit per baked cell: the stored
  vertices are exactly the corners of the cells whose 8 corners are all stored (checked at
  export), so the page rebuilds ``index`` (the ``i``-th stored vertex in flat order -> row
  ``i + 1``); raw density as float16 and the features quantised to uint8 per channel
  (``lo + q * scale``); row 0 is the empty row;
* the colour head's layers (float32), the code encoder's scale folded into the code columns;
* the deformer as the ONNX graph of its ``frame_warp`` at the warp lattice's vertices
  (framework/inference/web/deformer_graph.py): the page runs it on the frame's code and gets
  the frame's warp table -- the same table ``FrameWarp`` holds.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from framework.core.config import InferenceConfig
from framework.core.contracts import DeferredField
from framework.core.errors import ConfigError, InputError
from framework.geometry import grid
from framework.geometry.spherical_harmonics import MAX_DEGREE, real_sh
from framework.geometry.warp_lattice import WarpLattice, lattice_cells
from framework.inference.web.deformer_graph import frame_warp_graph
from framework.inference.web.manifest import (NUMBER, TEXT, Maybe, Rule, bits, check_shapes,
                                              count, floats, is_int, vector)
from framework.kernels.march import MAX_LOG_DENSITY

#: a baked package's arrays and their dtypes
ARRAYS = {"occupancy": "uint8", "baked_cells": "uint8", "density": "float16",
          "features": "uint8", "color_head": "float32", "warp_cells": "uint8"}

_LAYERS = Rule(lambda v: isinstance(v, list) and bool(v) and all(
    isinstance(shape, list) and len(shape) == 2 and all(is_int(x, 1) for x in shape)
    for shape in v), "a list of [out, in] sizes")

#: the sections of a baked package's manifest a reader uses, and their types
SCHEMA = {
    "occupancy": {"res": count(1, 1024), "aabb": vector(6), "box": vector(6),
                  "step": NUMBER, "early_stop_eps": NUMBER},
    "baked": {"res": count(1, 1024), "aabb": vector(6), "rows": count(1),
              "max_log_density": NUMBER,
              "feature_quant": {"lo": vector(), "scale": vector()}},
    "color_head": {"layers": _LAYERS, "feature_dim": count(1), "code_dim": count(0, 255),
                   "color_pad": NUMBER,
                   "direction": Maybe({"encoder": TEXT, "degree": count(0, 8)})},
    "warp": Maybe({"res": count(1, 1024), "aabb": vector(6)}),
}


def _linear(layer: torch.nn.Linear, weight: Optional[torch.Tensor] = None) -> np.ndarray:
    """A linear layer as ``W`` (row-major ``[out, in]``; ``weight`` in its place) then ``b``."""
    weight = layer.weight if weight is None else weight
    return np.concatenate([weight.detach().float().numpy().ravel(),
                           layer.bias.detach().float().numpy().ravel()])


def _identity_scale(encoder, dim: int, where: str) -> float:
    """The factor of a code encoder that scales the code (folded into the weights), read off
    the encoder itself on probe codes; any other encoder is refused (the page scales only)."""
    if encoder is None:
        return 1.0
    probe = torch.randn(8, dim, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        out = encoder(probe)
    scale = float(out[0, 0] / probe[0, 0]) if out.shape == probe.shape else math.nan
    if not (math.isfinite(scale) and torch.allclose(out, probe * scale, rtol=1e-5, atol=1e-6)):
        raise ConfigError(f"export.format=web: {where} does not scale the code (its output "
                          f"{list(out.shape)} is not a multiple of the code); the page "
                          "evaluates an identity code encoder only")
    return scale


def _direction_degree(encoder) -> int:
    """The degree of a direction encoder that computes :func:`real_sh` (what the page's
    ``encodeDir`` evaluates), read off the encoder on probe directions; others are refused."""
    d = torch.nn.functional.normalize(
        torch.randn(32, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    with torch.no_grad():
        out = encoder(d)
    degree = round(math.sqrt(out.shape[-1]))
    if not (1 <= degree <= MAX_DEGREE and out.shape == (32, degree ** 2) and
            torch.allclose(out, real_sh(d, degree), atol=1e-6)):
        raise ConfigError(f"export.format=web: the colour head's direction encoder "
                          f"{type(encoder).__name__} is not the real spherical harmonics the "
                          "page evaluates")
    return degree


def _color_pad(head) -> float:
    """The pad of the head's widened sigmoid ``(1 + 2 pad) sigmoid(x) - pad``, read off the
    head itself (its output at pre-activations 0 and far below 0); another activation is
    refused."""
    probe = copy.deepcopy(head)
    last = [m for m in probe.net if isinstance(m, torch.nn.Linear)][-1]
    inputs = (torch.zeros(1, head.cfg.feature_dim), torch.tensor([[0.0, 0.0, 1.0]]),
              torch.zeros(1, head.code_dim) if head.uses_code else None)
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(-100.0)
        pad = -float(probe(*inputs)[0, 0])
        last.bias.zero_()
        middle = float(probe(*inputs)[0, 0])
    if not (0 <= pad < 0.5 and abs(middle - 0.5) < 1e-6):
        raise ConfigError("export.format=web: the colour head's activation is not the widened "
                          "sigmoid the page evaluates")
    return pad


def _color_head(head, feature_dim: int) -> Tuple[Dict[str, Any], np.ndarray]:
    """The colour head's layers (code scale folded in) and what the page needs to know."""
    layers = [m for m in head.net if isinstance(m, torch.nn.Linear)]
    direction = None
    if head.dir_encoder is not None:
        direction = {"encoder": "sh", "degree": _direction_degree(head.dir_encoder)}
    code_dim = head.code_dim if head.uses_code else 0
    first = layers[0].weight.detach().clone()
    if code_dim:
        first[:, -code_dim:] *= _identity_scale(head.code_encoder, code_dim,
                                                "field.code_encoder")
    blobs = [_linear(layers[0], first)] + [_linear(layer) for layer in layers[1:]]
    meta = {"layers": [[int(m.out_features), int(m.in_features)] for m in layers],
            "feature_dim": feature_dim, "direction": direction, "code_dim": int(code_dim),
            "color_pad": _color_pad(head)}
    return meta, np.concatenate(blobs).astype(np.float32)


def _baked_cells(sparse) -> torch.Tensor:
    """The baked cells as a mask ``[res^3]``: those whose 8 corners are all stored; refused
    unless their corners are exactly the stored vertices, in row order (module docstring)."""
    res, stored = sparse.res, sparse.index > 0
    mask = stored[grid.cell_corners(torch.arange(res ** 3), res)].all(1)
    vertices = grid.cell_vertices(torch.nonzero(mask).squeeze(1), res)
    if not torch.equal(grid.vertex_rows(vertices, res), sparse.index.to(torch.int32)):
        raise InputError("export.format=web: the baked grid's stored vertices are not the "
                         "corners of whole cells in row order (not a task=bake grid)")
    return mask


def build_baked(avatar, warp_grid_res: Optional[int]
                ) -> Tuple[Dict[str, Any], Optional[Dict[str, Any]], Dict[str, np.ndarray]]:
    """The baked sections of the manifest, its ``deformer`` section, and the arrays; the warp
    lattice has ``warp_grid_res`` cells per side (None: ``inference.warp_grid_res``'s default,
    as the framework's renderer)."""
    graph = avatar.graph
    field, occupancy = graph.field, graph.occupancy_grid()
    sparse = field.sparse_grid() if isinstance(field, DeferredField) else None
    if sparse is None:
        raise ConfigError("export.format=web needs a baked avatar: run task=bake first, then "
                          "export the baked checkpoint")
    if sparse.activation != "trunc_exp" or occupancy is None or occupancy.cone_angle != 0:
        raise ConfigError("export.format=web: the page marches a trunc_exp baked grid with an "
                          "occupancy grid of fixed steps (sampler.cone_angle=0)")
    box = occupancy.occupied_box()
    if box is None:
        raise InputError("export.format=web: the avatar's occupancy grid is empty")
    cells = _baked_cells(sparse)
    features = sparse.features.float().numpy()
    lo, hi = features[1:].min(0), features[1:].max(0)
    scale = np.maximum(hi - lo, 1e-12) / 255.0
    quantised = np.clip(np.rint((features - lo) / scale), 0, 255).astype(np.uint8)
    res = InferenceConfig().warp_grid_res if warp_grid_res is None else warp_grid_res
    head_meta, head = _color_head(field.color_head, int(features.shape[1]))
    arrays = {"occupancy": bits(occupancy.occupied), "baked_cells": bits(cells),
              "density": sparse.density.float().numpy().astype(np.float16),
              "features": quantised, "color_head": head}
    deformer, warp = None, None
    if not graph.deformer.rigid:
        lattice = WarpLattice.of(occupancy, res)
        warp_cells = torch.zeros(lattice.res ** 3, dtype=torch.bool)
        warp_cells[lattice_cells(occupancy.occupied, occupancy.res, lattice.res)] = True
        arrays["warp_cells"] = bits(warp_cells)
        data, error = frame_warp_graph(graph.deformer, lattice.points, graph.code_dim,
                                       graph.deformer.cfg.name)
        arrays["deformer_onnx"] = np.frombuffer(data, np.uint8)
        deformer = {"name": graph.deformer.cfg.name, "points": int(len(lattice.points)),
                    "max_error": error}
        warp = {"res": lattice.res, "aabb": floats(lattice.aabb)}
    sections = {
        "occupancy": {"res": int(occupancy.res), "aabb": floats(occupancy.aabb),
                      "box": floats(box), "step": float(occupancy.step_size),
                      "early_stop_eps": float(occupancy.early_stop_eps)},
        "baked": {"res": int(sparse.res), "aabb": floats(sparse.aabb),
                  "rows": int(features.shape[0]), "max_log_density": MAX_LOG_DENSITY,
                  "feature_quant": {"lo": floats(lo), "scale": floats(scale)}},
        "color_head": head_meta, "warp": warp,
    }
    return sections, deformer, arrays


def check_baked(manifest: Dict[str, Any], package, where: str) -> None:
    """The arrays agree with the numbers the page indexes them by (a row out of range would be
    read as garbage, not an error, on a GPU); ``check_fields`` has checked every field."""
    arrays = package.arrays
    if (manifest["deformer"] is None) != (manifest["warp"] is None):
        raise InputError(f"{where}: the manifest has a deformer without a warp lattice, or a "
                         "warp lattice without a deformer")
    occ, baked = manifest["occupancy"]["res"], manifest["baked"]
    rows, feature_dim = baked["rows"], manifest["color_head"]["feature_dim"]
    needs = {"occupancy": [-(-occ ** 3 // 8)], "baked_cells": [-(-baked["res"] ** 3 // 8)],
             "density": [rows], "features": [rows, feature_dim]}
    if manifest["warp"] is not None:
        wres = manifest["warp"]["res"]
        needs["warp_cells"] = [-(-wres ** 3 // 8)]
    check_shapes(arrays, needs, where)
    if manifest["warp"] is not None:
        w = len(grid.cell_vertices(package.cells("warp_cells", wres), wres))
        if manifest["deformer"]["points"] != w:
            raise InputError(f"{where}: the deformer moves {manifest['deformer']['points']} "
                             f"points; the warp lattice has {w} vertices")
    stored = len(package.baked_vertices())
    if stored != rows - 1:
        raise InputError(f"{where}: baked_cells stores {stored} vertices, the tables have "
                         f"{rows - 1} rows")
