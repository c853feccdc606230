"""The page's vendored JavaScript (framework/inference/web/page/vendor/, web/vendor.py): the
files are exactly what web/package-lock.json pins, each ships with its licence, the server
serves only them (the WASM gzipped, as stored), and no page file loads code from elsewhere."""

from __future__ import annotations

import gzip
import hashlib
import json
import re

import pytest

from tests.conftest import REPO
from tests.web_splats import splat_checkpoint, splat_variants  # noqa: F401  (the fixture)

PAGE = REPO / "framework" / "inference" / "web" / "page"


def licence_file(package):  # web/vendor.py's rule
    return "LICENSE-" + package.lstrip("@").replace("/", "-") + ".txt"


def _vendor():
    return json.loads((PAGE / "vendor" / "vendor.json").read_text())


def test_vendored_files_are_what_the_lock_pins_with_their_licences():
    lock = json.loads((REPO / "web" / "package-lock.json").read_text())["packages"]
    pinned = json.loads((REPO / "web" / "package.json").read_text())["dependencies"]
    for name, item in _vendor().items():
        assert item["version"] == lock[f"node_modules/{item['package']}"]["version"] == \
            pinned[item["package"]]
        data = (PAGE / "vendor" / item["stored"]).read_bytes()
        if item["stored"].endswith(".gz"):
            data = gzip.decompress(data)
        assert hashlib.sha256(data).hexdigest() == item["sha256"], name
        licence = (PAGE / "vendor" / licence_file(item["package"])).read_text()
        assert "MIT License" in licence or "Apache License" in licence


def test_no_page_file_loads_code_from_another_origin():
    for path in list(PAGE.glob("*.js")) + list(PAGE.glob("*.html")):
        code = "\n".join(line for line in path.read_text().splitlines()
                         if not line.lstrip().startswith("//"))
        assert not re.search(r"https?://", code), f"{path.name} names a URL"


def test_the_server_serves_the_vendored_files_and_nothing_else(splat_checkpoint, tmp_path):  # noqa: F811
    import urllib.error
    import urllib.request

    from framework.inference.web.package import export_web
    from framework.inference.web.server import serving

    export_web(splat_variants(splat_checkpoint)["rigid"], tmp_path / "pkg")  # a table to serve
    wasm = next(n for n in _vendor() if n.endswith(".wasm"))
    with serving(tmp_path / "pkg") as url:
        base = url + "/vendor/"
        request = urllib.request.Request(base + wasm, headers={"Accept-Encoding": "gzip"})
        with urllib.request.urlopen(request) as response:
            assert response.headers["Content-Type"] == "application/wasm"
            assert response.headers["Content-Encoding"] == "gzip"
            body = gzip.decompress(response.read())
        assert hashlib.sha256(body).hexdigest() == _vendor()[wasm]["sha256"]
        for name in ("vendor.json", "..%2Favatar.js", "LICENSE-onnxruntime-web.txt"):
            with pytest.raises(urllib.error.HTTPError, match="404"):
                urllib.request.urlopen(base + name)
