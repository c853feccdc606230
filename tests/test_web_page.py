"""The receiver's page (framework/inference/web/page/) in headless Chromium: its WebGL2 render
of a web package matches the framework's fused marcher on the same camera and code, for a
rigid avatar and a deformed frame, and a damaged package is refused with its reason."""

from __future__ import annotations

import base64

import numpy as np
import pytest
import torch

from tests.browser import browser, page_until
from tests.web_avatar import avatar_variants, web_baked  # noqa: F401  (the fixture)

SIZE = 40
#: a warp lattice coarser than the tiny avatar's 16^3 occupancy grid (inference.warp_grid_res)
WARP_RES = 8
#: page vs framework: float16 density, uint8 features and the page's 8-bit canvas differ from
#: the framework's float32 tables and image by far less than this (measured: ~60 dB)
MIN_PSNR = 40.0


def _camera(size):
    from framework.geometry.cameras import round_table_seats

    K, c2h = round_table_seats(6, 0.6, 0.0, 30.0, (size, size))[2]
    return torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(c2h, dtype=torch.float32)


def _framework_view(avatar, code):
    from framework.core.config import InferenceConfig

    renderer = avatar.renderer(InferenceConfig(kernels="warp", warp_grid_res=WARP_RES))
    assert renderer.active["fused_march"]
    frame = renderer.prepare(code)
    return renderer.render_view(*_camera(SIZE), SIZE, SIZE, frame), frame


def _psnr(a, b):
    return float(-10 * np.log10(np.mean((a - b) ** 2)))


def _page_view(page, code):
    K, c2h = _camera(SIZE)
    data = page.evaluate("([c, k, s]) => window.roundtable.seats[0].renderView(c, k, s, s)",
                         [{"K": K.tolist(), "camToHead": c2h.tolist()}, code.tolist(), SIZE])
    return np.frombuffer(base64.b64decode(data), np.uint8).reshape(SIZE, SIZE, 4)[..., :3] / 255.0


@pytest.fixture(scope="module")
def packages(web_baked, tmp_path_factory):  # noqa: F811
    from framework.inference.web.package import export_web

    root = tmp_path_factory.mktemp("pages")
    avatars = avatar_variants(web_baked)
    for name, avatar in avatars.items():
        export_web(avatar, root / name, warp_grid_res=WARP_RES)
    return root, avatars


@pytest.mark.parametrize("variant", ["rigid", "deformed"])
def test_page_render_matches_the_fused_marcher(packages, variant):
    from framework.inference.web.server import serving

    root, avatars = packages
    avatar = avatars[variant]
    code = torch.randn(avatar.graph.code_dim, generator=torch.Generator().manual_seed(1))
    truth, frame = _framework_view(avatar, code)
    rgb = truth["rgb"].clamp(0, 1).numpy()
    assert truth["opacity"].max() > 0.9  # opaque rays: early termination is exercised
    with serving(root / variant) as url, browser() as context:
        page = context.new_page()
        page.goto(url)
        page_until(page, "() => window.roundtable.ready || window.roundtable.error", "the page")
        assert page.evaluate("() => window.roundtable.error") is None
        assert page.evaluate("() => window.roundtable.seats.map(s => s.name)") == [variant]
        image = _page_view(page, code)
        if variant == "deformed":
            table = np.array(page.evaluate("() => Array.from(window.roundtable.seats[0]"
                                           ".avatar.lastWarp)"))
            warp = frame.warp.table[1:].numpy()
            np.testing.assert_allclose(table.reshape(-1, 4)[1:, :3], warp, atol=1e-4)  # f16 weights
            moved = np.abs(warp - frame.warp.lattice.points.numpy()).max()
            cell = float((avatar.graph.field.aabb[3:] - avatar.graph.field.aabb[:3]).max()) / \
                avatar.graph.field.res
            assert moved > cell  # the warp matters at the grid's scale
    psnr = _psnr(image, rgb)
    print(f"{variant}: page vs fused marcher {psnr:.1f} dB PSNR ({SIZE}x{SIZE})")
    assert psnr >= MIN_PSNR
    other = _framework_view(avatar, -code)[0]["rgb"].clamp(0, 1).numpy()
    if variant == "deformed":  # another code is another image: the code reaches the page
        assert _psnr(image, other) < psnr - 10


def test_page_refuses_a_damaged_package_saying_why(packages, tmp_path):
    import shutil

    from framework.inference.web.server import serving

    root, _ = packages
    bad = shutil.copytree(root / "rigid", tmp_path / "bad")
    with serving(bad) as url, browser() as context:
        data = (bad / "density.bin").read_bytes()
        (bad / "density.bin").write_bytes(bytes([data[0] ^ 1]) + data[1:])  # after the check
        page = context.new_page()
        page.goto(url)
        error = page_until(page, "() => window.roundtable.error", "the refusal")
        assert page.inner_text("#seat-0 figcaption") == "bad: refused: " + error  # one line
    assert "density.bin does not match its SHA-256" in error


def test_page_shows_whose_avatar_and_refuses_another_key_or_a_forged_signature(packages,
                                                                               tmp_path):
    import json

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from framework.inference.web.package import build_package, write_package
    from framework.inference.web.provenance import consent_record, public_hex
    from framework.inference.web.server import serving

    _, avatars = packages
    manifest, arrays = build_package(avatars["rigid"])
    alice, mallory = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    for name, key in (("alice", alice), ("mallory", mallory)):
        write_package({**manifest, "consent": consent_record(key, "Alice", __file__)}, arrays,
                      tmp_path / name / "alice", key.sign)  # both seat "alice"
    expect = {"roster": {"alice": public_hex(alice)}}  # the call's key for alice

    def status(folder, after_start=None):
        with serving(folder, page_config=expect) as url, browser() as context:
            if after_start:
                after_start(folder)
            page = context.new_page()
            page.goto(url)
            page_until(page, "() => window.roundtable.ready || window.roundtable.error", "page")
            waiting.append(page.evaluate("() => window.roundtable.waiting"))
            return (page.evaluate("() => window.roundtable.error"),
                    page.inner_text("#seat-0 figcaption"))

    waiting = []
    error, shown = status(tmp_path / "alice" / "alice")
    assert error is None and shown.startswith(f"alice: Alice's avatar (key "
                                              f"{public_hex(alice)[:16]}")
    # served without a relay: the page says nothing will arrive (issue 33)
    assert waiting[0].startswith("nothing: this server has no relay (serve.relay=false)")

    error, _ = status(tmp_path / "mallory" / "alice")
    assert error.startswith(f"the package is signed by key {public_hex(mallory)[:16]}..., not "
                            "by the participant's key")

    def rename(folder):  # after the server's own check: the page checks again
        m = json.loads((folder / "manifest.json").read_text())
        m["consent"]["who"] = "Bob"
        (folder / "manifest.json").write_text(json.dumps(m))

    error, shown = status(tmp_path / "alice" / "alice", rename)
    assert error == "the package's signature does not verify with the key of Bob (forged or " \
                    "altered)" and shown == "alice: refused: " + error


def test_serve_refuses_a_bad_web_package_before_loading_anything(tmp_path):
    from framework.core import registry
    from framework.core.errors import InputError
    from tests.conftest import compose

    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "manifest.json").write_text('{"format": "something else"}')
    cfg = compose(["task=serve", f"serve.web_package={tmp_path / 'pkg'}"])  # no checkpoint
    with pytest.raises(InputError, match="is not a Roundtable web avatar package"):
        registry.build("task", cfg.task).run(cfg, tmp_path)
