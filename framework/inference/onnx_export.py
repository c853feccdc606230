"""The trained radiance function as ONNX, and an ONNX Runtime backend with the graph's interface.

What is exported is the model part of :class:`~framework.rendering.graph.AvatarGraph` -- deformer,
encoders and field MLPs -- as ``radiance(x [M,3], dirs [M,3], codes [M,C]) -> (sigma [M],
rgb [M,3])`` (and ``density(x, codes) -> sigma``, its colour-free part), with a dynamic sample axis
(``torch.onnx.export(..., dynamo=True)``; the legacy exporter fails on the hash grid's
``bitwise_xor``). The sampler and the compositor stay in torch, so :class:`OnnxRadiance` plugs
into the graph through ``AvatarGraph.use_radiance_backend`` and every task renders unchanged.

Per-frame deformer work (``dq_grid``'s node network) is exported as its own graph,
``frame(code [1,C]) -> state`` (the node transforms ``[A, 8]``), and the per-sample graphs take
that state as an input. Why not code-in-graph: a frame is rendered in many sample chunks (and an
early-termination density pass), so a node network inside the per-sample graph would run once
per call instead of once per frame, and "one code for the whole batch?" is a data-dependent
branch that ``torch.export`` cannot trace. ``offset``'s state is its code's first-layer
features; a deformer without per-frame state (``none``) exports the per-sample warp with the codes
as input.

An export is a directory: ``radiance.onnx``, ``density.onnx``, optionally ``frame.onnx``, and
``export.json`` (format, the avatar's code size and scene box, a fingerprint of the weights it
was made from, the SHA-256 of every ``.onnx`` file, and the verification against PyTorch on
random samples).

An export is untrusted on load: every file must match its digest (a file copied from another
export, or damaged, is refused), the manifest's fingerprint must be the checkpoint's weights, and
because anyone can rewrite a manifest, the backend is checked against the checkpoint's own torch
modules on fresh random samples before it renders (:meth:`OnnxRadiance.check_matches`).
"""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np
import torch
from torch import nn

from framework.core.config import InferenceConfig
from framework.core.contracts import RadianceBackend, check_tensor
from framework.core.errors import ConfigError, InputError, RoundtableError
from framework.core.io import atomic_dir, atomic_path, write_json
from framework.core.jsonread import read_json
from framework.core.profiling import PROFILER

FORMAT = "roundtable-onnx-export"
#: 2: the manifest holds the SHA-256 of every ``.onnx`` file (version 1 had none).
VERSION = 2
MANIFEST = "export.json"
#: the graphs of an export: file -> (input names it may take, output names it must give)
GRAPHS = {"radiance.onnx": ({"x", "dirs", "codes", "state"}, ["sigma", "rgb"]),
          "density.onnx": ({"x", "dirs", "codes", "state"}, ["sigma"]),
          "frame.onnx": ({"code"}, ["state"])}
#: random samples on which a loaded export is checked against the checkpoint's torch modules,
#: and the difference it may show: ten times the export's default tolerance, far below what
#: another avatar's (or a perturbed) function differs by.
LOAD_CHECK_SAMPLES = 2048
LOAD_TOLERANCE = 1e-2


def weights_fingerprint(graph: nn.Module) -> str:
    """sha256 over the exported modules' state (deformer and field: names, shapes, values; the
    sampler stays in torch): an export names the exact weights it was made from, so it is never
    paired with another checkpoint by mistake."""
    digest = hashlib.sha256()
    state = {**graph.deformer.state_dict(prefix="deformer."),
             **graph.field.state_dict(prefix="field.")}
    for name, value in sorted(state.items()):
        array = value.detach().cpu().contiguous()
        digest.update(f"{name}:{array.dtype}:{list(array.shape)}".encode())
        digest.update(array.numpy().tobytes() if array.dtype != torch.bfloat16
                      else array.float().numpy().tobytes())
    return digest.hexdigest()


# ------------------------------------------------------------------------- traced modules

class _Canonical(nn.Module):
    """Observed -> canonical points, per sample, with the frame's deformer state as an input."""

    def __init__(self, graph):
        super().__init__()
        self.deformer, self.rigid = graph.deformer, graph.deformer.rigid

    def forward(self, x, codes, state):
        if self.rigid:
            return x
        if state is not None:
            return self.deformer.warp_with_state(x, state)
        return self.deformer(x, codes)[0]


class _Radiance(nn.Module):
    def __init__(self, graph):
        super().__init__()
        self.canonical, self.field = _Canonical(graph), graph.field

    def forward(self, x, dirs, codes=None, state=None):
        return self.field(self.canonical(x, codes, state), dirs, codes)


class _FrameState(nn.Module):
    def __init__(self, graph):
        super().__init__()
        self.deformer = graph.deformer

    def forward(self, code):
        return self.deformer.frame_state(code[0])


def _signbit(x):
    """``prims.signbit`` (from ``copysign`` in the DQ blend) has no ONNX op: ``1 / x < 0`` is
    exact for every non-NaN ``x``, signed zeros included."""
    from onnxscript import opset18 as op

    return op.Less(op.Reciprocal(x), op.CastLike(0.0, x))


def export_module(module: nn.Module, inputs: Dict[str, Optional[torch.Tensor]], outputs,
            path: Path) -> None:
    """One ``torch.onnx.export(dynamo=True)`` of ``module(**inputs)`` (None: an absent input);
    every input but ``state`` and ``code`` has the dynamic sample axis 0. Written atomically."""
    import logging
    import warnings

    for name in ("onnx_ir", "onnxscript", "torch.onnx"):  # per-pass INFO lines under Hydra
        logging.getLogger(name).setLevel(logging.WARNING)
    samples = torch.export.Dim("samples")
    names = [k for k, v in inputs.items() if v is not None]
    dynamic = {k: ({0: samples} if v is not None and k not in ("state", "code") else None)
               for k, v in inputs.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            program = torch.onnx.export(
                module, tuple(inputs.values()), dynamo=True, input_names=names,
                output_names=list(outputs), dynamic_shapes=dynamic, verbose=False,
                custom_translation_table={torch.ops.prims.signbit.default: _signbit})
        except Exception as err:
            raise RoundtableError(f"ONNX export of {path.name} failed: "
                                  f"{type(err).__name__}: {str(err).splitlines()[0]}") from None
    with atomic_path(path) as tmp:
        program.save(str(tmp))


def _density_from_radiance(radiance: Path, path: Path) -> None:
    """``density.onnx``: the part of the radiance graph that computes ``sigma`` (the colour
    head cut away), extracted from the ONNX graph instead of tracing
    again -- the same nodes, so density and radiance can never disagree."""
    import onnx
    import onnx.utils

    graph = onnx.load(str(radiance)).graph
    producer = {out: node for node in graph.node for out in node.output}
    needed, todo = set(), ["sigma"]
    while todo:  # the graph inputs sigma depends on (dirs only through a Shape, if at all)
        name = todo.pop()
        if name in needed:
            continue
        needed.add(name)
        todo.extend(producer[name].input if name in producer else [])
    inputs = [i.name for i in graph.input if i.name in needed]
    with atomic_path(path) as tmp:
        onnx.utils.extract_model(str(radiance), str(tmp), inputs, ["sigma"],
                                 check_model=True)


# --------------------------------------------------------------------------------- export

def random_samples(graph, n: int, seed: int) -> Dict[str, torch.Tensor]:
    """Points uniform in the scene box (plus 5% margin), unit directions, one normal code."""
    g = torch.Generator().manual_seed(seed)
    lo, hi = graph.aabb[:3].cpu(), graph.aabb[3:].cpu()
    pad = 0.05 * (hi - lo)
    x = lo - pad + (hi - lo + 2 * pad) * torch.rand(n, 3, generator=g)
    dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    code = torch.randn(graph.code_dim, generator=g)
    device = graph.aabb.device
    return {"x": x.to(device), "dirs": dirs.to(device), "code": code.to(device)}


@torch.no_grad()
def export_onnx(graph, out_dir: "str | Path", verify_samples: int = 65536, seed: int = 0,
                tolerance: float = 1e-3, source: str = "") -> Dict:
    """Export ``graph``'s radiance/density (and per-frame state) to ``out_dir``; verify them.

    Verification runs ONNX Runtime and PyTorch on ``verify_samples`` fresh random samples and
    one random code; the max abs differences are returned and stored in the manifest. A diff
    above ``tolerance`` (rgb absolute; sigma relative to ``max(1, |sigma|)``) is an error.
    """
    if graph.splatted:
        raise ConfigError("task=export: a Gaussian head (a splat field) has no per-point "
                          "radiance function to export to ONNX: it renders by rasterising its "
                          "splats, in Python only so far")
    if verify_samples < 1:
        raise ConfigError(f"export.verify_samples={verify_samples}: must be >= 1")
    if not tolerance > 0:
        raise ConfigError(f"export.tolerance={tolerance}: must be > 0")
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and
                                               not (out / MANIFEST).is_file())):
        raise InputError(f"{out} exists and is not a Roundtable ONNX export; refusing to "
                         "replace it (choose another export.output)")
    with atomic_dir(out) as work:  # a kill leaves the previous export whole
        report, seconds = _write_export(graph, work, verify_samples, seed, source)
    if _mismatch(report, tolerance):
        raise RoundtableError(f"ONNX export in {out} does not match PyTorch: "
                              f"{_mismatch(report, tolerance)}")
    return {**report, "export_seconds": seconds}


def _mismatch(report: Dict[str, float], tolerance: float) -> str:
    """What of a :func:`verify` report exceeds ``tolerance`` ('' when nothing does)."""
    if report["rgb_max_abs_diff"] <= tolerance and report["sigma_max_rel_diff"] <= tolerance:
        return ""
    return (f"max |d rgb| = {report['rgb_max_abs_diff']:.3g}, max relative |d sigma| = "
            f"{report['sigma_max_rel_diff']:.3g} (tolerance {tolerance:g})")


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_export(graph, out: Path, verify_samples: int, seed: int, source: str
                  ) -> Tuple[Dict, float]:
    """The export's files in ``out`` and its verification report; export time in seconds."""
    graph = graph.eval()
    example = random_samples(graph, 4096, seed)
    x, dirs, code = example["x"], example["dirs"], example["code"]
    has_code = graph.code_dim > 0
    codes = code.reshape(1, -1).expand(len(x), -1).contiguous() if has_code else None
    state = None if graph.deformer.rigid or not has_code else graph.deformer.frame_state(code)
    started = time.perf_counter()
    export_module(_Radiance(graph), dict(x=x, dirs=dirs, codes=codes, state=state),
                  ("sigma", "rgb"), out / "radiance.onnx")
    _density_from_radiance(out / "radiance.onnx", out / "density.onnx")
    if state is not None:
        export_module(_FrameState(graph), dict(code=code.reshape(1, -1)), ("state",),
                      out / "frame.onnx")
    seconds = time.perf_counter() - started

    manifest = {"format": FORMAT, "version": VERSION, "code_dim": graph.code_dim,
                "aabb": graph.aabb.cpu().tolist(), "frame_state": state is not None,
                "fingerprint": weights_fingerprint(graph), "source": source,
                "files": {p.name: _sha256(p.read_bytes()) for p in sorted(out.glob("*.onnx"))},
                "versions": _versions()}
    write_json(out / MANIFEST, manifest)
    report = verify(graph, OnnxRadiance(out), verify_samples, seed + 1)
    manifest["verification"] = report
    write_json(out / MANIFEST, manifest)
    return report, seconds


def verify(graph, backend: "OnnxRadiance", n: int, seed: int) -> Dict[str, float]:
    """Max differences ONNX Runtime vs PyTorch on ``n`` random samples (radiance and density)."""
    s = random_samples(graph, n, seed)
    code = s["code"] if graph.code_dim else None
    codes = code.reshape(1, -1).expand(n, -1) if graph.code_dim else None
    attached = graph.backend
    graph.use_radiance_backend(None)  # the reference is the torch modules
    try:
        with torch.no_grad():
            frame = graph.prepare(code)
            sigma_t, rgb_t, _ = graph.radiance(s["x"], s["dirs"], codes, frame)
            density_t = graph.density(s["x"], code, frame)
    finally:
        graph.use_radiance_backend(attached)
    state = backend.frame_state(code)
    sigma_o, rgb_o = backend.radiance(s["x"], s["dirs"], codes, state)
    density_o = backend.density(s["x"], codes, state)
    rel = lambda a, b: float(((a - b).abs() / b.abs().clamp(min=1.0)).max())  # noqa: E731
    return {"samples": n,
            "sigma_max_abs_diff": float((sigma_o - sigma_t).abs().max()),
            "sigma_max_rel_diff": max(rel(sigma_o, sigma_t), rel(density_o, density_t)),
            "rgb_max_abs_diff": float((rgb_o - rgb_t).abs().max()),
            "density_max_abs_diff": float((density_o - density_t).abs().max()),
            "sigma_max": float(sigma_t.abs().max())}


def _versions() -> Dict[str, str]:
    import onnx
    import onnxruntime

    return {"torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__}


# -------------------------------------------------------------------------------- backend

def read_manifest(path: "str | Path") -> Tuple[Path, Dict]:
    """``(export dir, manifest)`` for an export directory or its ``export.json``, every field's
    presence and type checked (the manifest is untrusted)."""
    path = Path(path).expanduser()
    root = path.parent if path.name == MANIFEST else path
    file = root / MANIFEST
    if not file.is_file():
        raise InputError(f"ONNX export {path} not found: expected a directory written by "
                         f"task=export (with {MANIFEST})")
    manifest = read_json(file, "ONNX export manifest", 2 ** 20)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"{file} is not a Roundtable ONNX export manifest")
    if manifest.get("version") != VERSION:
        raise InputError(f"ONNX export {file} has version {manifest.get('version')!r}; this "
                         f"Roundtable reads version {VERSION} (export it again with task=export)")
    _check_fields(file, manifest)
    return root, manifest


def _check_fields(file: Path, manifest: Dict) -> None:
    def bad(key: str, expected: str) -> InputError:
        return InputError(f"ONNX export manifest {file} is damaged: {key} is "
                          f"{str(manifest.get(key))[:80]!r}, expected {expected}")

    code_dim, aabb = manifest.get("code_dim"), manifest.get("aabb")
    if isinstance(code_dim, bool) or not isinstance(code_dim, int) or code_dim < 0:
        raise bad("code_dim", "a count >= 0")
    if not isinstance(manifest.get("frame_state"), bool):
        raise bad("frame_state", "true or false")
    if not (isinstance(aabb, list) and len(aabb) == 6 and
            all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
                for v in aabb)):
        raise bad("aabb", "6 finite numbers")
    if not isinstance(manifest.get("fingerprint"), str):
        raise bad("fingerprint", "a SHA-256 in hex")
    names = _graph_files(manifest)
    files = manifest.get("files")
    if not (isinstance(files, dict) and sorted(files) == sorted(names) and
            all(isinstance(v, str) for v in files.values())):
        raise bad("files", f"the SHA-256 of each of {', '.join(names)}")


def _graph_files(manifest: Dict) -> list:
    return ["radiance.onnx", "density.onnx"] + (["frame.onnx"] if manifest["frame_state"] else [])


class OnnxRadiance(RadianceBackend):
    """ONNX Runtime in place of the graph's torch modules: ``frame_state(code [C])`` (the
    per-frame graph, once), ``radiance(x, dirs, codes, state) -> (sigma, rgb)`` and
    ``density(x, codes, state) -> sigma``.

    Tensors cross to ONNX Runtime as float32 numpy arrays and come back on the input's device and
    dtype. ``threads`` (0: torch's thread count, so comparisons are like for like) sets its
    intra-op pool; ``chunk`` bounds the samples per call (memory).
    """

    def __init__(self, path: "str | Path", threads: int = 0, chunk: int = 262144):
        import onnxruntime as ort

        if threads < 0 or chunk < 1:
            raise ConfigError(f"onnx backend: threads={threads} must be >= 0 and chunk={chunk} "
                              ">= 1")
        self.root, self.manifest = read_manifest(path)
        self.code_dim = int(self.manifest["code_dim"])
        self.chunk = chunk
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        # no busy-waiting between calls: torch (sampler, compositor) runs in between, on the
        # same cores, and spinning ONNX Runtime threads would steal them
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")

        def session(name):
            # the bytes that were checked are the bytes that are loaded (no second read)
            file = self.root / name
            if not file.is_file():
                raise InputError(f"ONNX export {self.root}: {name} is missing")
            data = file.read_bytes()
            if _sha256(data) != self.manifest["files"][name]:
                raise InputError(f"ONNX export {self.root}: {name} does not match the digest in "
                                 f"its {MANIFEST} (damaged, or copied from another export); "
                                 "export it again with task=export")
            try:
                loaded = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])
            except Exception as err:
                raise InputError(f"ONNX model {file} cannot be loaded: "
                                 f"{_first_line(err)}") from None
            takes, gives = GRAPHS[name]
            inputs = {i.name for i in loaded.get_inputs()}
            outputs = [o.name for o in loaded.get_outputs()]
            if not inputs <= takes or outputs != gives:
                raise InputError(f"ONNX model {file} is not an export's {name}: it takes "
                                 f"{sorted(inputs)} and gives {outputs}, expected inputs among "
                                 f"{sorted(takes)} and outputs {gives}")
            return loaded

        self._radiance = session("radiance.onnx")
        self._density = session("density.onnx")
        self._frame = session("frame.onnx") if self.manifest["frame_state"] else None
        self._inputs = {id(s): {i.name for i in s.get_inputs()}
                        for s in (self._radiance, self._density)}

    def check_matches(self, graph) -> None:
        """Refuse to stand in for a graph with other weights (a stale or foreign export): the
        manifest must name its weights, and since a manifest can be edited, the graphs must
        compute what its torch modules compute, on fresh random samples."""
        if weights_fingerprint(graph) != self.manifest["fingerprint"]:
            raise InputError(f"ONNX export {self.root} was made from other weights than this "
                             f"checkpoint ({self.manifest.get('source') or 'unknown source'}); "
                             "export it again with task=export")
        seed = int.from_bytes(os.urandom(4), "little")  # samples a forged export cannot know
        mismatch = _mismatch(verify(graph, self, LOAD_CHECK_SAMPLES, seed), LOAD_TOLERANCE)
        if mismatch:
            raise InputError(f"ONNX export {self.root} does not compute this checkpoint's "
                             f"radiance ({mismatch}): its manifest was edited or its files "
                             "replaced; export it again with task=export")

    # -- per frame
    def frame_state(self, code: Optional[torch.Tensor]) -> Optional[np.ndarray]:
        """Run the per-frame graph once for one code ``[C]`` (None: nothing per frame)."""
        if self._frame is None or code is None:
            return None
        check_tensor("onnx backend: one expression code", code, (self.code_dim,))
        with PROFILER.section("model.onnx"):
            try:
                return self._frame.run(None, {"code": _numpy(code.reshape(1, -1))})[0]
            except Exception as err:
                raise InputError(f"ONNX export {self.root}: frame.onnx fails on a "
                                 f"{self.code_dim}-value code: {_first_line(err)}") from None

    # -- per sample
    def radiance(self, x: torch.Tensor, dirs: torch.Tensor, codes: Optional[torch.Tensor],
                 state: Optional[np.ndarray]):
        check_tensor("onnx backend x", x, (None, 3))
        check_tensor("onnx backend dirs", dirs, (x.shape[0], 3))
        feeds = self._feeds(x, codes, state)
        feeds["dirs"] = dirs
        sigma, rgb = self._run(self._radiance, feeds, x, state, (x.shape[0],), (x.shape[0], 3))
        return sigma, rgb

    def density(self, x: torch.Tensor, codes: Optional[torch.Tensor],
                state: Optional[np.ndarray]) -> torch.Tensor:
        check_tensor("onnx backend x", x, (None, 3))
        feeds = self._feeds(x, codes, state)
        feeds["dirs"] = x  # if the graph kept dirs, it reads only its shape (see the export)
        return self._run(self._density, feeds, x, state, (x.shape[0],))[0]

    def _feeds(self, x: torch.Tensor, codes: Optional[torch.Tensor],
               state: Optional[np.ndarray]) -> Dict[str, torch.Tensor]:
        feeds = {"x": x}
        if self.code_dim:
            if codes is None:
                raise InputError(f"onnx backend needs expression codes [N, {self.code_dim}]")
            check_tensor("onnx backend codes", codes, (x.shape[0], self.code_dim))
            feeds["codes"] = codes
        if self._frame is not None and state is None and self.code_dim:
            raise InputError("onnx backend: this export takes the frame's state; pass "
                             "frame_state(code) of the frame's code")
        return feeds

    def _run(self, session, feeds: Dict[str, torch.Tensor], like: torch.Tensor,
             state: Optional[np.ndarray], *shapes):
        n = like.shape[0]
        if n == 0:
            return tuple(like.new_zeros(s) for s in shapes)
        names = self._inputs[id(session)]
        parts = []
        with PROFILER.section("model.onnx"):
            for start in range(0, n, self.chunk):
                sl = slice(start, start + self.chunk)
                inputs = {k: _numpy(v[sl]) for k, v in feeds.items() if k in names}
                if "state" in names:
                    inputs["state"] = state
                try:
                    parts.append(session.run(None, inputs))
                except Exception as err:  # ONNX Runtime's own errors: a graph that does not fit
                    raise InputError(f"ONNX export {self.root} fails on its inputs: "
                                     f"{_first_line(err)}") from None
        return tuple(torch.from_numpy(np.concatenate([p[i] for p in parts]))
                     .to(device=like.device, dtype=like.dtype) for i in range(len(shapes)))


def _first_line(err: Exception) -> str:
    return f"{type(err).__name__}: {(str(err).strip().splitlines() or [''])[0][:200]}"


def _numpy(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy())


def use_backend(avatar, options: InferenceConfig, threads: int = 0) -> None:
    """Select how ``avatar.graph`` evaluates its model (``inference.backend``): ``torch`` (its
    own modules) or ``onnx`` (ONNX Runtime on the export in ``inference.onnx_model``, checked to
    hold the same weights)."""
    if options.backend == "torch":
        avatar.graph.use_radiance_backend(None)
        return
    if not options.onnx_model:
        raise ConfigError("inference.backend=onnx needs inference.onnx_model=<directory "
                          "written by task=export>")
    onnx = OnnxRadiance(options.onnx_model, threads=threads)
    if onnx.code_dim != avatar.graph.code_dim:
        raise InputError(f"ONNX export {onnx.root} takes {onnx.code_dim}-channel codes; the "
                         f"checkpoint has {avatar.graph.code_dim}")
    onnx.check_matches(avatar.graph)
    avatar.graph.use_radiance_backend(onnx)
