"""A deformer's per-frame work as an ONNX graph a browser runs (ONNX Runtime Web, WASM).

Why: the page used to carry a hand-written JavaScript copy of ``dq_grid``, so a change to the
plugin silently broke the browser and no other deformer could reach it. Now the graph is
exported from the plugin's own module (``Deformer.frame_warp(points)``: ``code [C] -> moved
points [N, 3]`` for the fixed points a package needs moved per frame -- the warp lattice's
vertices of a baked avatar, the free splats of a Gaussian head) and checked against that module
at export: a graph that does not reproduce it is refused in one line, never shipped.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Tuple

import numpy as np
import torch

from framework.core.errors import ConfigError, InputError
from framework.inference.onnx_export import export_module

#: the codes a graph is checked on: zero, and normalised codes of spread 1 and 3 (the codes a
#: call sends are normalised by the clip's expression statistics)
CHECK_CODES = 6
#: the most a checked graph's points may differ from the module's, in metres (0.1 mm: far
#: below a pixel at any seat, far above float32 rounding)
TOLERANCE = 1e-4


def check_codes(code_dim: int, seed: int = 0) -> torch.Tensor:
    """``[CHECK_CODES, C]``: the zero code, then random normal codes of spread 1 and 3."""
    g = torch.Generator().manual_seed(seed)
    codes = torch.randn(CHECK_CODES, code_dim, generator=g)
    codes[0] = 0.0
    codes[CHECK_CODES // 2:] *= 3.0
    return codes


def _session(data: bytes):
    """An ONNX Runtime session of the graph on one CPU thread (the page runs it on one too)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])


def frame_warp_graph(deformer, points: torch.Tensor, code_dim: int, name: str
                     ) -> Tuple[bytes, float]:
    """The ONNX bytes of ``deformer.frame_warp(points)`` (input ``code [C]``, output ``moved
    [N, 3]``) and the largest difference from the module over :func:`check_codes`; refused
    in one line when that exceeds :data:`TOLERANCE`."""
    module = deformer.frame_warp(points.detach().float()).eval()
    codes = check_codes(code_dim)
    with tempfile.TemporaryDirectory(prefix="roundtable-deformer-") as tmp:
        path = Path(tmp) / "deformer.onnx"
        export_module(module, {"code": codes[1].clone()}, ("moved",), path)
        data = path.read_bytes()
    session = _session(data)
    error = 0.0
    with torch.no_grad():
        for code in codes:
            truth = module(code).numpy()
            got = session.run(["moved"], {"code": code.numpy()})[0]
            if got.shape != truth.shape:
                raise ConfigError(f"export.format=web: the {name} deformer's graph gives points "
                                  f"{list(got.shape)}, its module {list(truth.shape)}")
            error = max(error, float(np.abs(got - truth).max()) if truth.size else 0.0)
    if not error <= TOLERANCE:
        raise ConfigError(f"export.format=web: the {name} deformer's ONNX graph does not match "
                          f"its module (max {error:.3g} m over {CHECK_CODES} codes, tolerance "
                          f"{TOLERANCE:g} m); the page could not draw this deformer")
    return data, error


def check_graph(data: bytes, code_dim: int, points: int, where: str) -> None:
    """A package's graph, untrusted: it loads, takes ``code [code_dim]`` and maps the zero code
    to finite ``[points, 3]`` -- what the page runs (one line naming the cause otherwise)."""
    try:
        session = _session(data)
        inputs = [(i.name, i.shape) for i in session.get_inputs()]
        if inputs != [("code", [code_dim])]:
            raise InputError(f"{where}: the deformer graph takes {inputs}, not code "
                             f"[{code_dim}]")
        moved = session.run(["moved"], {"code": np.zeros(code_dim, np.float32)})[0]
    except InputError:
        raise
    except Exception as err:  # ONNX Runtime's errors are many kinds; each is one line here
        raise InputError(f"{where}: the deformer graph does not load or run: "
                         f"{str(err).splitlines()[0][:200]}") from None
    if list(moved.shape) != [points, 3] or not np.isfinite(moved).all():
        raise InputError(f"{where}: the deformer graph gives {list(moved.shape)} points, the "
                         f"manifest says [{points}, 3] (or a non-finite point)")
