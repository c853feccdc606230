"""An avatar as a web avatar package: what a browser needs to render it, and nothing else.

Why: with the package loaded once per call, a receiver's page renders the sender from a code per
frame (framework/inference/web/page/), so the server relays bytes instead of rendering views.

A package is a folder: ``manifest.json`` (format, version, ``kind``, the numbers the page needs,
and per file its dtype, shape, size and SHA-256, framework/inference/web/manifest.py) and one
little-endian ``<name>.bin`` array per file. Two kinds, chosen by the avatar's field:

* ``baked`` (a ``task=bake`` avatar): the grid the page ray-marches
  (framework/inference/web/baked_package.py);
* ``splats`` (``field=gaussians``): the Gaussians the page rasterises
  (framework/inference/web/splat_package.py).

Both carry the avatar's code statistics and face model (the seat geometry and the sender's pose
fit), and a non-rigid avatar's deformer as an ONNX graph (``deformer_onnx``,
framework/inference/web/deformer_graph.py) that the page runs with ONNX Runtime Web.

A package is untrusted on load (:func:`read_package`): the manifest is bounded JSON, only
known file names are read (no path can leave the folder), every file must have the declared
size and digest, every field is type-checked, the arrays' shapes and indices must agree with
the manifest, the deformer graph must load and map a code to its points, and the whole must fit
:data:`MAX_BYTES`. Signing is framework/inference/web/provenance.py's.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import numpy as np
import torch

from framework.core.errors import InputError
from framework.core.io import atomic_dir, write_json
from framework.core.jsonread import read_bytes, read_json
from framework.geometry import grid
from framework.inference.web import baked_package, splat_package
from framework.inference.web.deformer_graph import check_graph
from framework.inference.web.manifest import (FORMAT, MANIFEST, NUMBER, SIGNATURE, TEXT,
                                              VERSION, Maybe, check_sections, count, entry,
                                              floats, is_int, little_endian, one_of, shown,
                                              vector)

__all__ = ["MANIFEST", "SIGNATURE", "MAX_BYTES", "WebPackage", "build_package",
           "write_package", "read_package", "check_manifest", "export_web"]

#: the issue's budget per avatar (a page loads it once per call)
MAX_BYTES = 20 * 2 ** 20
#: each kind's own arrays and manifest sections
KINDS = {"baked": (baked_package.ARRAYS, baked_package.SCHEMA, baked_package.check_baked),
         "splats": (splat_package.ARRAYS, splat_package.SCHEMA, splat_package.check_splats)}
#: the arrays of every kind (``face_<key>`` entries are float32)
COMMON_ARRAYS = {"deformer_onnx": "uint8"}
_FACE = re.compile(r"^face_[a-z0-9_]{1,40}$")
#: a manifest is numbers and names: far below this
_MANIFEST_MAX = 2 ** 20

#: every kind's sections a reader uses, and their types (issue 32)
SCHEMA = {
    "kind": one_of(*KINDS),
    "avatar": {"code_dim": count(1, 255), "aabb": vector(6), "background": vector(3),
               "expression_mean": vector(), "expression_std": vector(), "step": count(),
               "code_source": TEXT},
    "deformer": Maybe({"name": TEXT, "points": count(1, 2 ** 24), "max_error": NUMBER}),
}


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
        """The stored lattice vertices, sorted: the ``i``-th has row ``i + 1`` (baked kind)."""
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

def build_package(avatar, warp_grid_res: Optional[int] = None):
    """The manifest (without ``files``) and arrays of ``avatar``'s web package: a Gaussian
    head's splats, or a baked avatar's grid (``warp_grid_res``: its warp lattice's cells per
    side, None for ``inference.warp_grid_res``'s default)."""
    graph = avatar.graph
    if graph.splatted:
        kind, (sections, deformer, arrays) = "splats", splat_package.build_splats(avatar)
    else:
        kind = "baked"
        sections, deformer, arrays = baked_package.build_baked(avatar, warp_grid_res)
    for key, value in avatar.face_model.items():
        name = f"face_{key.lower()}"
        if not _FACE.match(name):
            raise InputError(f"export.format=web: face-model array name {key!r} is not a plain "
                             "name")
        arrays[name] = np.asarray(value, np.float32)
    manifest = {
        "format": FORMAT, "version": VERSION, "kind": kind,
        "avatar": {"code_dim": int(graph.code_dim), "aabb": floats(graph.aabb),
                   "background": floats(avatar.background),
                   "expression_mean": floats(avatar.expression_mean),
                   "expression_std": floats(avatar.expression_std), "step": avatar.step,
                   "code_source": avatar.code_source},
        "deformer": deformer, **sections}
    return manifest, arrays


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
    manifest = {**manifest, "files": {k: entry(a) for k, a in sorted(arrays.items())}}
    with atomic_dir(out) as tmp:
        for name, array in arrays.items():
            (tmp / f"{name}.bin").write_bytes(little_endian(array).tobytes())
        write_json(tmp / MANIFEST, manifest)
        if sign is not None:
            (tmp / SIGNATURE).write_bytes(sign((tmp / MANIFEST).read_bytes()))
    return out


# ------------------------------------------------------------------------------ load

def _allowed(name: str, kind: str) -> str:
    own = KINDS[kind][0]
    if name in own:
        return own[name]
    if name in COMMON_ARRAYS:
        return COMMON_ARRAYS[name]
    if _FACE.match(name):
        return "float32"
    raise InputError(f"web package: unknown file {name!r} in the manifest")


def check_manifest(manifest: Any, where: str) -> Dict[str, Dict[str, Any]]:
    """The manifest's format, version, every field a reader uses and the file table, each
    type-checked before it is used (one line naming the cause)."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(f"{where} is not a Roundtable web avatar package (format "
                         f"{manifest.get('format') if isinstance(manifest, dict) else None!r:.60})")
    if manifest.get("version") != VERSION:
        raise InputError(f"{where}: package version {manifest.get('version')!r:.60}; this "
                         f"Roundtable reads version {VERSION} (export it again)")
    check_sections(manifest, SCHEMA, where)
    check_sections(manifest, KINDS[manifest["kind"]][1], where)
    files = manifest.get("files")
    if not isinstance(files, dict) or not files:
        raise InputError(f"{where}: the manifest lists no files")
    total = 0
    for name, item in files.items():
        dtype = _allowed(name, manifest["kind"])
        if not isinstance(item, dict):
            raise InputError(f"{where}: the manifest's entry for {name} is {shown(item)}; "
                             "expected an object {dtype, shape, bytes, sha256}")
        shape = item.get("shape")
        if item.get("dtype") != dtype or not isinstance(shape, list) or \
                not all(is_int(s, 0, 2 ** 40) for s in shape):
            raise InputError(f"{where}: {name} must be {dtype} with a shape of sizes")
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize
        if item.get("bytes") != nbytes or not re.fullmatch(r"[0-9a-f]{64}",
                                                          str(item.get("sha256"))):
            raise InputError(f"{where}: {name}'s size or digest entry is malformed")
        total += nbytes
    if total > MAX_BYTES:
        raise InputError(f"{where}: {total / 2 ** 20:.1f} MiB of arrays, over the "
                         f"{MAX_BYTES // 2 ** 20} MiB budget")
    if (manifest["deformer"] is None) != ("deformer_onnx" not in files):
        raise InputError(f"{where}: the manifest's deformer section and its deformer_onnx "
                         "file disagree (one without the other)")
    return files


def read_package(folder: "str | Path") -> WebPackage:
    """A package folder, verified (module docstring), or one :class:`InputError`."""
    folder = Path(folder)
    where = f"web package {folder}"
    manifest = read_json(folder / MANIFEST, "web package manifest", _MANIFEST_MAX)
    files = check_manifest(manifest, where)
    arrays = {}
    for name, item in files.items():
        data = read_bytes(folder / f"{name}.bin", f"{where}: file", item["bytes"])
        if len(data) != item["bytes"]:
            raise InputError(f"{where}: {name}.bin has {len(data)} bytes, the manifest says "
                             f"{item['bytes']}")
        if hashlib.sha256(data).hexdigest() != item["sha256"]:
            raise InputError(f"{where}: {name}.bin does not match its SHA-256 in the manifest "
                             "(damaged or replaced)")
        arrays[name] = np.frombuffer(data, np.dtype(item["dtype"]).newbyteorder("<")) \
            .reshape(item["shape"])
    package = WebPackage(manifest, arrays, folder)
    KINDS[manifest["kind"]][2](manifest, package, where)
    if manifest["deformer"] is not None:
        check_graph(arrays["deformer_onnx"].tobytes(), manifest["avatar"]["code_dim"],
                    manifest["deformer"]["points"], where)
    return package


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
