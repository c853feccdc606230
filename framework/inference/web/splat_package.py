"""A Gaussian head's part of a web package (``field=gaussians``): the splats in their canonical,
mesh-bound form (``SplatField.bound_splats``), so the page places them for each received code
itself (framework/inference/web/page/splats.js) and rasterises them as the framework does.

* the splats as float16 (means, unit quaternions, standard deviations, opacities, SH
  coefficients; the page's render of a float16 package matches the framework's float32 render
  far above the 8-bit canvas's resolution: tests/test_web_splats.py) and each splat's triangle
  (int32, -1 free);
* the face mesh the bound splats ride on: triangles (uint16), the mean vertices and the code
  basis (float32), as the field holds them;
* the deformer as the ONNX graph of its ``frame_warp`` at the free splats' means
  (framework/inference/web/deformer_graph.py): the page runs it on the frame's code.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import numpy as np
import torch

from framework.core.errors import InputError
from framework.inference.web.deformer_graph import frame_warp_graph
from framework.inference.web.manifest import check_shapes, count

#: a splat package's arrays and their dtypes
ARRAYS = {"splat_means": "float16", "splat_quats": "float16", "splat_scales": "float16",
          "splat_opacity": "float16", "splat_sh": "float16", "splat_triangle": "int32",
          "mesh_triangles": "uint16", "mesh_base": "float32", "mesh_basis": "float32"}

#: the sections of a splat package's manifest a reader uses, and their types
SCHEMA = {"splats": {"count": count(0, 4_000_000), "free": count(0, 4_000_000),
                     "sh_k": count(1, 4), "vertices": count(0, 65535),
                     "triangles": count(0, 2 ** 20)}}


def _half(t: torch.Tensor) -> np.ndarray:
    return t.detach().float().numpy().astype(np.float16)


def build_splats(avatar) -> Tuple[Dict[str, Any], Optional[Dict[str, Any]],
                                  Dict[str, np.ndarray]]:
    """The ``splats`` section, the ``deformer`` section (None when rigid or nothing is free)
    and the arrays of a Gaussian head's package."""
    graph = avatar.graph
    bound = graph.field.bound_splats()
    if bound.sh.shape[1] not in (1, 4):
        raise InputError(f"export.format=web: {bound.sh.shape[1]} SH coefficients per channel; "
                         "the page shades degree 0 or 1")
    if len(bound.mesh_base) > 65535:
        raise InputError(f"export.format=web: a face mesh of {len(bound.mesh_base)} vertices; "
                         "the package indexes at most 65535")
    arrays = {"splat_means": _half(bound.means), "splat_quats": _half(bound.quats),
              "splat_scales": _half(bound.scales), "splat_opacity": _half(bound.opacities),
              "splat_sh": _half(bound.sh),
              "splat_triangle": bound.triangle.numpy().astype(np.int32),
              "mesh_triangles": bound.triangles.numpy().astype(np.uint16).reshape(-1, 3),
              "mesh_base": bound.mesh_base.float().numpy().reshape(-1, 3),
              "mesh_basis": bound.mesh_basis.float().numpy().reshape(graph.code_dim, -1, 3)}
    free = torch.nonzero(bound.triangle < 0).squeeze(1)
    deformer = None
    if not graph.deformer.rigid and len(free):
        data, error = frame_warp_graph(graph.deformer, bound.means[free], graph.code_dim,
                                       graph.deformer.cfg.name)
        arrays["deformer_onnx"] = np.frombuffer(data, np.uint8)
        deformer = {"name": graph.deformer.cfg.name, "points": int(len(free)),
                    "max_error": error}
    sections = {"splats": {"count": len(bound), "free": int(len(free)),
                           "sh_k": int(bound.sh.shape[1]), "vertices": len(bound.mesh_base),
                           "triangles": len(bound.triangles)}}
    return sections, deformer, arrays


def check_splats(manifest: Dict[str, Any], package, where: str) -> None:
    """The arrays agree with the counts the page indexes them by, and every index is in range
    (a triangle or vertex out of range would be read as garbage on a GPU, not refused)."""
    arrays, s = package.arrays, manifest["splats"]
    n, v, t = s["count"], s["vertices"], s["triangles"]
    code_dim = manifest["avatar"]["code_dim"]
    needs = {"splat_means": [n, 3], "splat_quats": [n, 4], "splat_scales": [n, 3],
             "splat_opacity": [n], "splat_sh": [n, s["sh_k"], 3], "splat_triangle": [n],
             "mesh_triangles": [t, 3], "mesh_base": [v, 3], "mesh_basis": [code_dim, v, 3]}
    check_shapes(arrays, needs, where)
    triangle = arrays["splat_triangle"]
    if n and (int(triangle.min()) < -1 or int(triangle.max()) >= t):
        raise InputError(f"{where}: splat_triangle names a triangle outside the mesh's {t}")
    if t and int(arrays["mesh_triangles"].max()) >= v:
        raise InputError(f"{where}: mesh_triangles names a vertex outside the mesh's {v}")
    free = int((triangle < 0).sum())
    if free != s["free"]:
        raise InputError(f"{where}: {free} free splats, the manifest says {s['free']}")
    deformer = manifest["deformer"]
    if deformer is not None and deformer["points"] != free:
        raise InputError(f"{where}: the deformer moves {deformer['points']} points; the "
                         f"package has {free} free splats")
    for name in ("splat_means", "splat_quats", "splat_scales", "splat_opacity", "splat_sh",
                 "mesh_base", "mesh_basis"):
        if not np.isfinite(arrays[name]).all():
            raise InputError(f"{where}: {name} holds a non-finite number")
