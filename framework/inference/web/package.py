"""A baked avatar as a web avatar package: what a browser needs to render it, and nothing else.

Why: with the package loaded once per call, a receiver's page renders the sender from a code per
frame (framework/inference/web/page/), so the server relays bytes instead of rendering views.

A package is a folder: ``manifest.json`` (format, version, the numbers the page's marcher needs,
and per file its dtype, shape, size and SHA-256) and one little-endian ``<name>.bin`` array per
entry of :data:`ARRAYS` (plus ``face_<key>.bin`` for the face model). What it holds, and why so:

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
* the deformer (``dq_grid``) as what the page evaluates per frame: the node network's first
  layer at the nodes (positions are fixed, so their encoding is precomputed), its code columns,
  trunk and output layer, and per warp-lattice vertex the blend's node slots and weights (they
  depend on positions only; uint16 and float16); the page runs the network on the code,
  blends, and gets the frame's warp table -- the same table ``FrameWarp`` holds;
* the face model's arrays (the seat geometry and the sender's pose fit).

A package is untrusted on load (:func:`read_package`): the manifest is bounded JSON, only
known file names are read (no path can leave the folder), every file must have the declared
size and digest, and the whole must fit :data:`MAX_BYTES`. Signing is
framework/inference/web/provenance.py's.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np
import torch

from framework.core.errors import ConfigError, InputError
from framework.core.io import atomic_dir, write_json
from framework.core.jsonread import read_bytes, read_json

FORMAT = "roundtable-web-avatar"
VERSION = 1
MANIFEST = "manifest.json"
#: the owner's signature of the manifest's bytes (framework/inference/web/provenance.py)
SIGNATURE = "manifest.sig"
#: the issue's budget per avatar (a page loads it once per call)
MAX_BYTES = 20 * 2 ** 20
#: the arrays of a package and their dtypes (``face_<key>`` entries are float32)
ARRAYS = {"occupancy": "uint8", "baked_cells": "uint8", "density": "float16",
          "features": "uint8", "color_head": "float32", "warp_cells": "uint8",
          "deform_nodes": "float32",
          "deform_pos": "float32", "deform_code": "float32", "deform_net": "float32",
          "warp_slots": "uint16", "warp_weights": "float16"}
_FACE = re.compile(r"^face_[a-z0-9_]{1,40}$")
#: a manifest is numbers and names: far below this
_MANIFEST_MAX = 2 ** 20


@dataclass
class WebPackage:
    """A verified package: its manifest and its arrays (numpy, declared shapes)."""

    manifest: Dict[str, Any]
    arrays: Dict[str, np.ndarray]
    folder: Path

    def cells(self, name: str, res: int) -> torch.Tensor:
        """Flat ids of the cells set in the bit mask ``name`` of a ``res^3`` grid."""
        bits = np.unpackbits(self.arrays[name], bitorder="little")[:res ** 3]
        return torch.from_numpy(np.flatnonzero(bits))

    def baked_vertices(self) -> torch.Tensor:
        """The stored lattice vertices, sorted: the ``i``-th has row ``i + 1``."""
        from framework.geometry import grid

        res = self.manifest["baked"]["res"]
        return grid.cell_vertices(self.cells("baked_cells", res), res)

    def features(self) -> np.ndarray:
        """The dequantised feature table ``[V + 1, F]`` (row 0 zero, as the framework's)."""
        q = self.manifest["baked"]["feature_quant"]
        out = np.asarray(q["lo"], np.float32) + self.arrays["features"] * \
            np.asarray(q["scale"], np.float32)
        out[0] = 0.0
        return out


# ------------------------------------------------------------------------------ export

def _linear(layer: torch.nn.Linear, weight: Optional[torch.Tensor] = None) -> np.ndarray:
    """A linear layer as ``W`` (row-major ``[out, in]``; ``weight`` in its place) then ``b``."""
    weight = layer.weight if weight is None else weight
    return np.concatenate([weight.detach().float().numpy().ravel(),
                           layer.bias.detach().float().numpy().ravel()])


def _identity_scale(encoder, where: str) -> float:
    """The scale of an identity code encoder (folded into the weights); others are refused."""
    if encoder is None:
        return 1.0
    if type(encoder).__name__ != "IdentityEncoder":
        raise ConfigError(f"export.format=web: {where} is {type(encoder).__name__}; the page "
                          "evaluates an identity code encoder only")
    return float(encoder.scale)


def _color_pad(head) -> float:
    """The pad of the head's widened sigmoid ``(1 + 2 pad) sigmoid(x) - pad``, read off the
    head itself (its output at pre-activations 0 and far below 0); another activation is
    refused."""
    import copy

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
        if type(head.dir_encoder).__name__ != "SphericalHarmonicsEncoder":
            raise ConfigError(f"export.format=web: the colour head's direction encoder is "
                              f"{type(head.dir_encoder).__name__}; the page evaluates 'sh'")
        direction = {"encoder": "sh", "degree": int(head.dir_encoder.degree)}
    code_dim = head.code_dim if head.uses_code else 0
    first = layers[0].weight.detach().clone()
    if code_dim:
        first[:, -code_dim:] *= _identity_scale(head.code_encoder, "field.code_encoder")
    blobs = [_linear(layers[0], first)] + [_linear(layer) for layer in layers[1:]]
    meta = {"layers": [[int(m.out_features), int(m.in_features)] for m in layers],
            "feature_dim": feature_dim, "direction": direction, "code_dim": int(code_dim),
            "color_pad": _color_pad(head)}
    return meta, np.concatenate(blobs).astype(np.float32)


def _deformer(graph, lattice) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    """``dq_grid`` as the page evaluates it (module docstring); rigid: nothing."""
    deformer = graph.deformer
    if deformer.rigid:
        return None, {}
    if type(deformer).__name__ != "DualQuaternionGridDeformer":
        raise ConfigError(f"export.format=web: the deformer is {deformer.cfg.name}; the page "
                          "evaluates dq_grid (or none, rigid)")
    if lattice is None:
        raise ConfigError("export.format=web: a deforming avatar needs an occupancy grid "
                          "(its warp grid lives on it)")
    mlp = deformer.mlp
    g = deformer.node_positions()
    if len(g) > 2 ** 16:
        raise ConfigError(f"export.format=web: {len(g)} deformer nodes; the package indexes "
                          "at most 65536")
    with torch.no_grad():
        pos = mlp.embed_pos(deformer.to_unit(g))
        slots, weights = deformer.neighbours(lattice.points)
    arrays = {"deform_nodes": g.float().numpy(), "deform_pos": pos.float().numpy(),
              "warp_slots": slots.numpy().astype(np.uint16),
              "warp_weights": weights.float().numpy().astype(np.float16)}
    if mlp.code_in is not None:
        scale = _identity_scale(mlp.code_encoder, "deformer.code_encoder")
        arrays["deform_code"] = (mlp.code_in.weight.detach() * scale).float().numpy()
    trunk = [m for m in mlp.trunk if isinstance(m, torch.nn.Linear)]
    arrays["deform_net"] = np.concatenate([_linear(m) for m in trunk + [mlp.out]]) \
        .astype(np.float32)
    meta = {"kind": "dq_grid", "nodes": int(g.shape[0]), "width": int(mlp.out.in_features),
            "trunk_layers": len(trunk), "out_dim": int(mlp.out.out_features),
            "rotation": deformer.cfg.rotation, "scale": float(deformer.scale),
            "k": int(slots.shape[1])}
    return meta, arrays


def build_package(avatar, warp_grid_res: Optional[int] = None
                  ) -> Tuple[Dict[str, Any], Dict[str, np.ndarray]]:
    """The manifest (without ``files``) and arrays of a baked avatar's web package; the warp
    lattice has ``warp_grid_res`` cells per side (None: ``inference.warp_grid_res``'s default,
    as the framework's renderer)."""
    from framework.core.config import InferenceConfig
    from framework.core.contracts import DeferredField
    from framework.geometry.warp_lattice import WarpLattice, lattice_cells
    from framework.kernels.march import MAX_LOG_DENSITY

    graph = avatar.graph
    if graph.splatted:
        raise ConfigError("task=export export.format=web: a Gaussian head (a splat field) has "
                          "no web package yet; the page renders baked avatars (task=bake)")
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
    lattice = None if graph.deformer.rigid else WarpLattice.of(occupancy, res)
    head_meta, head = _color_head(field.color_head, int(features.shape[1]))
    deform_meta, deform = _deformer(graph, lattice)
    arrays = {"occupancy": _bits(occupancy.occupied), "baked_cells": _bits(cells),
              "density": sparse.density.float().numpy().astype(np.float16),
              "features": quantised, "color_head": head, **deform}
    if lattice is not None:
        cells = torch.zeros(lattice.res ** 3, dtype=torch.bool)
        cells[lattice_cells(occupancy.occupied, occupancy.res, lattice.res)] = True
        arrays["warp_cells"] = _bits(cells)
    for key, value in avatar.face_model.items():
        name = f"face_{key.lower()}"
        if not _FACE.match(name):
            raise InputError(f"export.format=web: face-model array name {key!r} is not a plain "
                             "name")
        arrays[name] = np.asarray(value, np.float32)
    manifest = {
        "format": FORMAT, "version": VERSION,
        "avatar": {"code_dim": int(graph.code_dim), "aabb": _floats(graph.aabb),
                   "background": _floats(avatar.background),
                   "expression_mean": _floats(avatar.expression_mean),
                   "expression_std": _floats(avatar.expression_std), "step": avatar.step,
                   "code_source": avatar.code_source},
        "occupancy": {"res": int(occupancy.res), "aabb": _floats(occupancy.aabb),
                      "box": _floats(box), "step": float(occupancy.step_size),
                      "early_stop_eps": float(occupancy.early_stop_eps)},
        "baked": {"res": int(sparse.res), "aabb": _floats(sparse.aabb),
                  "rows": int(features.shape[0]), "max_log_density": MAX_LOG_DENSITY,
                  "feature_quant": {"lo": _floats(lo), "scale": _floats(scale)}},
        "color_head": head_meta, "deformer": deform_meta,
        "warp": None if lattice is None else {"res": lattice.res, "aabb": _floats(lattice.aabb)},
    }
    return manifest, arrays


def _baked_cells(sparse) -> torch.Tensor:
    """The baked cells as a mask ``[res^3]``: those whose 8 corners are all stored; refused
    unless their corners are exactly the stored vertices, in row order (module docstring)."""
    from framework.geometry import grid

    res, stored = sparse.res, sparse.index > 0
    mask = stored[grid.cell_corners(torch.arange(res ** 3), res)].all(1)
    vertices = grid.cell_vertices(torch.nonzero(mask).squeeze(1), res)
    if not torch.equal(grid.vertex_rows(vertices, res), sparse.index.to(torch.int32)):
        raise InputError("export.format=web: the baked grid's stored vertices are not the "
                         "corners of whole cells in row order (not a task=bake grid)")
    return mask


def _bits(mask: torch.Tensor) -> np.ndarray:
    return np.packbits(mask.numpy().astype(bool), bitorder="little")


def _floats(value) -> list:
    return [float(v) for v in np.asarray(torch.as_tensor(value).detach().cpu()).ravel()]


def _entry(array: np.ndarray) -> Dict[str, Any]:
    data = np.ascontiguousarray(array).astype(array.dtype.newbyteorder("<"), copy=False)
    return {"dtype": str(array.dtype), "shape": list(array.shape), "bytes": data.nbytes,
            "sha256": hashlib.sha256(data.tobytes()).hexdigest()}


def write_package(manifest: Dict[str, Any], arrays: Dict[str, np.ndarray], out: Path,
                  sign: Optional[Callable[[bytes], bytes]] = None) -> Path:
    """Write a package folder atomically (refused over :data:`MAX_BYTES` before writing);
    ``sign(manifest bytes) -> signature`` adds ``manifest.sig`` (provenance.py)."""
    total = sum(a.nbytes for a in arrays.values())
    if total > MAX_BYTES:
        largest = sorted(arrays, key=lambda k: -arrays[k].nbytes)[:3]
        raise InputError(f"export.format=web: the package would be {total / 2 ** 20:.1f} MiB, "
                         f"over the {MAX_BYTES // 2 ** 20} MiB budget (largest: "
                         + ", ".join(f"{k} {arrays[k].nbytes / 2 ** 20:.1f} MiB"
                                     for k in largest) + "); bake at a lower resolution")
    manifest = {**manifest, "files": {k: _entry(a) for k, a in sorted(arrays.items())}}
    with atomic_dir(out) as tmp:
        for name, array in arrays.items():
            (tmp / f"{name}.bin").write_bytes(np.ascontiguousarray(array).astype(
                array.dtype.newbyteorder("<"), copy=False).tobytes())
        write_json(tmp / MANIFEST, manifest)
        if sign is not None:
            (tmp / SIGNATURE).write_bytes(sign((tmp / MANIFEST).read_bytes()))
    return out


# ------------------------------------------------------------------------------ load

def _allowed(name: str) -> str:
    if name in ARRAYS:
        return ARRAYS[name]
    if _FACE.match(name):
        return "float32"
    raise InputError(f"web package: unknown file {name!r} in the manifest")


@dataclass(frozen=True)
class _Field:
    """One manifest value's rule: a test and what it expects, in words."""

    test: Callable[[Any], bool]
    what: str


def _is_int(value: Any, lo: int = 0, hi: int = 2 ** 31) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi


def _count(lo: int = 0, hi: int = 2 ** 31) -> _Field:
    return _Field(lambda v: _is_int(v, lo, hi), f"an integer in [{lo}, {hi}]")


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and \
        math.isfinite(value)


def _vector(n: Optional[int] = None) -> _Field:
    return _Field(lambda v: isinstance(v, list) and (n is None or len(v) == n) and
                  all(_finite(x) for x in v), f"a list of {n or 'finite'} numbers")


_NUMBER = _Field(_finite, "a finite number")
_TEXT = _Field(lambda v: isinstance(v, str), "a string")
_LAYERS = _Field(lambda v: isinstance(v, list) and bool(v) and all(
    isinstance(shape, list) and len(shape) == 2 and all(_is_int(x, 1) for x in shape)
    for shape in v), "a list of [out, in] sizes")


class _Maybe(dict):
    """A section that may be null (a rigid avatar has no deformer and no warp lattice)."""


#: every field of the manifest a reader uses, and its type (issue 32: ``occupancy.res: "x"``
#: was "the manifest lacks unsupported operand type(s) for ** or pow()")
_SCHEMA = {
    "avatar": {"code_dim": _count(1, 255), "aabb": _vector(6), "background": _vector(3),
               "expression_mean": _vector(), "expression_std": _vector(), "step": _count(),
               "code_source": _TEXT},
    "occupancy": {"res": _count(1, 1024), "aabb": _vector(6), "box": _vector(6),
                  "step": _NUMBER, "early_stop_eps": _NUMBER},
    "baked": {"res": _count(1, 1024), "aabb": _vector(6), "rows": _count(1),
              "max_log_density": _NUMBER,
              "feature_quant": {"lo": _vector(), "scale": _vector()}},
    "color_head": {"layers": _LAYERS, "feature_dim": _count(1), "code_dim": _count(0, 255),
                   "color_pad": _NUMBER,
                   "direction": _Maybe({"encoder": _TEXT, "degree": _count(0, 8)})},
    "deformer": _Maybe({"kind": _TEXT, "nodes": _count(1, 2 ** 16), "width": _count(1),
                        "trunk_layers": _count(0), "out_dim": _count(1), "rotation": _TEXT,
                        "scale": _NUMBER, "k": _count(1, 64)}),
    "warp": _Maybe({"res": _count(1, 1024), "aabb": _vector(6)}),
}


def _check_fields(value: Any, rule: Any, name: str, where: str) -> None:
    """``value`` against ``rule`` (a :class:`_Field`, or a section of them), before any use."""
    if isinstance(rule, _Field):
        if not rule.test(value):
            raise InputError(f"{where}: manifest field {name} is {_shown(value)}; expected "
                             f"{rule.what}")
        return
    if value is None and isinstance(rule, _Maybe):
        return
    if not isinstance(value, dict):
        raise InputError(f"{where}: manifest field {name} is {_shown(value)}; expected an "
                         f"object{' or null' if isinstance(rule, _Maybe) else ''}")
    for key, inner in rule.items():
        if key not in value:
            raise InputError(f"{where}: the manifest lacks {name}.{key}")
        _check_fields(value[key], inner, f"{name}.{key}", where)


def _shown(value: Any) -> str:
    text = json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else \
        str(value)
    return f"{type(value).__name__} {text[:40]}{'...' if len(text) > 40 else ''}"


def check_manifest(manifest: Any, where: str) -> Dict[str, Dict[str, Any]]:
    """The manifest's format, version, every field a reader uses and the file table, each
    type-checked before it is used (one line naming the cause)."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"{where} is not a Roundtable web avatar package (format "
                         f"{manifest.get('format') if isinstance(manifest, dict) else None!r:.60})")
    if manifest.get("version") != VERSION:
        raise InputError(f"{where}: package version {manifest.get('version')!r:.60}; this "
                         f"Roundtable reads version {VERSION} (export it again)")
    for key, rule in _SCHEMA.items():
        if key not in manifest:
            raise InputError(f"{where}: the manifest lacks {key}")
        _check_fields(manifest[key], rule, key, where)
    if (manifest["deformer"] is None) != (manifest["warp"] is None):
        raise InputError(f"{where}: the manifest has a deformer without a warp lattice, or a "
                         "warp lattice without a deformer")
    files = manifest.get("files")
    if not isinstance(files, dict) or not files:
        raise InputError(f"{where}: the manifest lists no files")
    total = 0
    for name, entry in files.items():
        dtype = _allowed(name)
        if not isinstance(entry, dict):
            raise InputError(f"{where}: the manifest's entry for {name} is {_shown(entry)}; "
                             "expected an object {dtype, shape, bytes, sha256}")
        shape = entry.get("shape")
        if entry.get("dtype") != dtype or not isinstance(shape, list) or \
                not all(_is_int(s, 0, 2 ** 40) for s in shape):
            raise InputError(f"{where}: {name} must be {dtype} with a shape of sizes")
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize
        if entry.get("bytes") != nbytes or not re.fullmatch(r"[0-9a-f]{64}",
                                                           str(entry.get("sha256"))):
            raise InputError(f"{where}: {name}'s size or digest entry is malformed")
        total += nbytes
    if total > MAX_BYTES:
        raise InputError(f"{where}: {total / 2 ** 20:.1f} MiB of arrays, over the "
                         f"{MAX_BYTES // 2 ** 20} MiB budget")
    return files


def read_package(folder: "str | Path") -> WebPackage:
    """A package folder, verified (module docstring), or one :class:`InputError`."""
    folder = Path(folder)
    where = f"web package {folder}"
    manifest = read_json(folder / MANIFEST, "web package manifest", _MANIFEST_MAX)
    files = check_manifest(manifest, where)
    arrays = {}
    for name, entry in files.items():
        data = read_bytes(folder / f"{name}.bin", f"{where}: file", entry["bytes"])
        if len(data) != entry["bytes"]:
            raise InputError(f"{where}: {name}.bin has {len(data)} bytes, the manifest says "
                             f"{entry['bytes']}")
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise InputError(f"{where}: {name}.bin does not match its SHA-256 in the manifest "
                             "(damaged or replaced)")
        arrays[name] = np.frombuffer(data, np.dtype(entry["dtype"]).newbyteorder("<")) \
            .reshape(entry["shape"])
    package = WebPackage(manifest, arrays, folder)
    _check_shapes(manifest, package, where)
    return package


def _check_shapes(manifest: Dict[str, Any], package: WebPackage, where: str) -> None:
    """The arrays agree with the numbers the page indexes them by (a row out of range would be
    read as garbage, not an error, on a GPU)."""
    arrays = package.arrays  # (check_manifest checked every field used here)
    occ, baked = manifest["occupancy"]["res"], manifest["baked"]
    rows, feature_dim = baked["rows"], manifest["color_head"]["feature_dim"]
    needs = {"occupancy": [-(-occ ** 3 // 8)], "baked_cells": [-(-baked["res"] ** 3 // 8)],
             "density": [rows], "features": [rows, feature_dim]}
    deformer = manifest["deformer"]
    if deformer is not None:
        from framework.geometry import grid

        wres = manifest["warp"]["res"]
        if list(arrays.get("warp_cells", np.zeros(0)).shape) != [-(-wres ** 3 // 8)]:
            raise InputError(f"{where}: warp_cells must have shape [{-(-wres ** 3 // 8)}]")
        w = len(grid.cell_vertices(package.cells("warp_cells", wres), wres))
        needs.update({"warp_slots": [w, deformer["k"]], "warp_weights": [w, deformer["k"]],
                      "deform_nodes": [deformer["nodes"], 3],
                      "deform_pos": [deformer["nodes"], deformer["width"]]})
    for name, shape in needs.items():
        if name not in arrays or list(arrays[name].shape) != shape:
            raise InputError(f"{where}: {name} must have shape {shape}, has "
                             f"{list(arrays[name].shape) if name in arrays else 'no file'}")
    if len(package.baked_vertices()) != rows - 1:
        raise InputError(f"{where}: baked_cells stores {len(package.baked_vertices())} "
                         f"vertices, the tables have {rows - 1} rows")
    if deformer is not None and arrays["warp_slots"].size and \
            int(arrays["warp_slots"].max()) >= deformer["nodes"]:
        raise InputError(f"{where}: warp_slots names a node outside the deformer's nodes")


def export_web(avatar, out: "str | Path", consent: Optional[Dict[str, Any]] = None,
               sign: Optional[Callable[[bytes], bytes]] = None,
               warp_grid_res: Optional[int] = None) -> Dict[str, float]:
    """Write ``avatar``'s package to ``out`` (with its consent record and signature, when
    given; the warp lattice as :func:`build_package`'s); its size and file count."""
    manifest, arrays = build_package(avatar, warp_grid_res)
    if consent is not None:
        manifest["consent"] = consent
    write_package(manifest, arrays, Path(out), sign)
    package = read_package(out)  # what a page will be handed, read back through the checks
    return {"package_bytes": float(sum(a.nbytes for a in package.arrays.values())),
            "package_files": float(len(package.arrays))}
