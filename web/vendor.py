"""Copy the page's pinned JavaScript builds from ``web/node_modules`` (``npm ci`` in web/) into
the Python package (framework/inference/web/page/vendor/), with their licences and a
``vendor.json`` naming each file's package, version and SHA-256.

Why vendored, not fetched: a call works on a closed network and ``pip`` alone sets a user up
(the page never loads code from a CDN); the server serves only the files vendor.json lists
(framework/inference/web/server.py), and tests/test_web_vendor.py checks that they are what the
lock file pins. The WASM binary is stored gzipped (3.8 MB instead of 15 MB) and served with
``Content-Encoding: gzip``.

Usage: ``cd web && npm ci && cd .. && python web/vendor.py``
"""

from __future__ import annotations

import gzip
import hashlib
import json
import shutil
import sys
from pathlib import Path

WEB = Path(__file__).resolve().parent
OUT = WEB.parent / "framework" / "inference" / "web" / "page" / "vendor"
#: package -> the files the page needs, relative to the package's folder
FILES = {"onnxruntime-web": ["dist/ort.wasm.bundle.min.mjs", "dist/ort-wasm-simd-threaded.wasm"],
         "@mediapipe/tasks-vision": ["vision_bundle.mjs", "wasm/vision_wasm_internal.js",
                                     "wasm/vision_wasm_internal.wasm"]}
MIT = """MIT License

Copyright (c) Microsoft Corporation. All rights reserved.

Permission is hereby granted, free of charge, to any person obtaining a copy
of this software and associated documentation files (the "Software"), to deal
in the Software without restriction, including without limitation the rights
to use, copy, modify, merge, publish, distribute, sublicense, and/or sell
copies of the Software, and to permit persons to whom the Software is
furnished to do so, subject to the following conditions:

The above copyright notice and this permission notice shall be included in all
copies or substantial portions of the Software.

THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND, EXPRESS OR
IMPLIED, INCLUDING BUT NOT LIMITED TO THE WARRANTIES OF MERCHANTABILITY,
FITNESS FOR A PARTICULAR PURPOSE AND NONINFRINGEMENT. IN NO EVENT SHALL THE
AUTHORS OR COPYRIGHT HOLDERS BE LIABLE FOR ANY CLAIM, DAMAGES OR OTHER
LIABILITY, WHETHER IN AN ACTION OF CONTRACT, TORT OR OTHERWISE, ARISING FROM,
OUT OF OR IN CONNECTION WITH THE SOFTWARE OR THE USE OR OTHER DEALINGS IN THE
SOFTWARE.

The WebAssembly build contains ONNX Runtime and the third-party code listed in
https://github.com/microsoft/onnxruntime/blob/main/ThirdPartyNotices.txt
(onnxruntime-web's npm package, from which these files are copied unchanged,
declares the MIT licence).
"""
#: MediaPipe's npm package ships no licence file: it declares Apache-2.0, the licence of the
#: MediaPipe models already shipped (framework/data/models/LICENSE), whose text is copied
LICENCES = {"onnxruntime-web": MIT,
            "@mediapipe/tasks-vision": "The files of @mediapipe/tasks-vision (Copyright Google LLC) "
            "are copied unchanged; its npm package declares the Apache License 2.0:\n\n" +
            (WEB.parent / "framework" / "data" / "models" / "LICENSE").read_text()}


def licence_file(package: str) -> str:
    """``LICENSE-<package>.txt``, the scope's ``@`` and ``/`` made plain."""
    return "LICENSE-" + package.lstrip("@").replace("/", "-") + ".txt"


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def main() -> int:
    lock = json.loads((WEB / "package-lock.json").read_text())["packages"]
    OUT.mkdir(parents=True, exist_ok=True)
    manifest = {}
    for package, names in FILES.items():
        version = lock[f"node_modules/{package}"]["version"]
        root = WEB / "node_modules" / package
        if not root.is_dir():
            print(f"vendor: {root} is missing: run `npm ci` in {WEB} first", file=sys.stderr)
            return 2
        for relative in names:
            name = Path(relative).name
            data = (root / relative).read_bytes()
            shipped = name + ".gz" if name.endswith(".wasm") else name
            if shipped != name:  # mtime 0: the same input gives the same bytes
                (OUT / shipped).write_bytes(gzip.compress(data, 9, mtime=0))
            else:
                shutil.copyfile(root / relative, OUT / shipped)
            manifest[name] = {"package": package, "version": version, "sha256": sha256(data),
                              "stored": shipped}
        (OUT / licence_file(package)).write_text(LICENCES[package])
    (OUT / "vendor.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    print(f"vendor: {len(manifest)} files into {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
