"""A Gaussian head in the browser (issue 29): its web package holds the splats in their
mesh-bound form and the deformer as an ONNX graph checked against the plugin's module, and the
page's WebGL2 splat render (page/splats.js, the deformer through ONNX Runtime Web) matches the
framework's rasteriser for the same code and camera, rigid and deformed."""

from __future__ import annotations

import base64

import numpy as np
import pytest
import torch

from framework.core.errors import ConfigError, InputError
from tests.browser import browser, page_until
from tests.web_splats import splat_checkpoint, splat_variants  # noqa: F401  (the fixture)

SIZE = 64
#: page vs rasteriser: float16 splats and the 8-bit canvas; the issue's bar
MIN_PSNR = 35.0


def _camera(seat=2):
    from framework.geometry.cameras import round_table_seats

    K, c2h = round_table_seats(6, 0.6, 0.0, 30.0, (SIZE, SIZE))[seat]
    return torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(c2h, dtype=torch.float32)


def _framework_view(avatar, code, seat=2):
    from framework.core.config import InferenceConfig

    renderer = avatar.renderer(InferenceConfig(kernels="warp"))
    frame = renderer.prepare(code)
    return renderer.render_view(*_camera(seat), SIZE, SIZE, frame), frame


def _psnr(a, b):
    return float(-10 * np.log10(max(np.mean((a - b) ** 2), 1e-20)))


def _page_view(page, code, seat=2):
    K, c2h = _camera(seat)
    data = page.evaluate("([c, k, s]) => window.roundtable.seats[0].renderView(c, k, s, s)",
                         [{"K": K.tolist(), "camToHead": c2h.tolist()}, code.tolist(), SIZE])
    return np.frombuffer(base64.b64decode(data), np.uint8).reshape(SIZE, SIZE, 4)[..., :3] / 255.0


@pytest.fixture(scope="module")
def packages(splat_checkpoint, tmp_path_factory):  # noqa: F811
    from framework.inference.web.package import export_web

    root = tmp_path_factory.mktemp("splat_pages")
    avatars = splat_variants(splat_checkpoint)
    sizes = {name: export_web(avatar, root / name) for name, avatar in avatars.items()}
    return root, avatars, sizes


def test_the_package_holds_the_bound_splats_and_a_checked_deformer_graph(packages):
    from framework.inference.web.package import read_package

    root, avatars, sizes = packages
    pkg = read_package(root / "deformed")
    bound = avatars["deformed"].graph.field.bound_splats()
    assert pkg.manifest["kind"] == "splats" and pkg.manifest["splats"]["count"] == len(bound)
    np.testing.assert_array_equal(pkg.arrays["splat_triangle"], bound.triangle.numpy())
    np.testing.assert_allclose(pkg.arrays["splat_means"].astype(np.float32), bound.means,
                               rtol=2 ** -10, atol=1e-7)  # float16
    free = int((bound.triangle < 0).sum())
    assert 0 < free < len(bound) and pkg.manifest["deformer"]["points"] == free
    assert pkg.manifest["deformer"]["max_error"] <= 1e-4
    assert read_package(root / "rigid").manifest["deformer"] is None  # rigid: no graph
    assert sizes["deformed"]["package_bytes"] < 5 * 2 ** 20


@pytest.mark.parametrize("variant", ["rigid", "deformed"])
def test_page_splats_match_the_rasteriser(packages, variant):
    from framework.inference.web.server import serving

    root, avatars, _ = packages
    avatar = avatars[variant]
    code = torch.randn(avatar.graph.code_dim, generator=torch.Generator().manual_seed(1)) * 2
    truth, frame = _framework_view(avatar, code)
    rgb = truth["rgb"].clamp(0, 1).numpy()
    assert truth["opacity"].max() > 0.5  # the head is in view
    with serving(root / variant) as url, browser() as context:
        page = context.new_page()
        page.goto(url)
        page_until(page, "() => window.roundtable.ready || window.roundtable.error", "the page")
        assert page.evaluate("() => window.roundtable.error") is None
        image = _page_view(page, code)
        means = np.array(page.evaluate("() => Array.from(window.roundtable.seats[0]"
                                       ".avatar.means)")).reshape(-1, 3)
        side = _page_view(page, code, seat=4)
        # a GPU whose points are small: the wide splats go as triangle pairs, in order
        page.evaluate("() => { window.roundtable.seats[0].avatar.maxPoint = 3; }")
        as_quads = _page_view(page, code)
    # every splat where the framework puts it: bound ones by the mesh, free ones by the graph
    np.testing.assert_allclose(means, frame.splats.means.numpy(), atol=2e-4)  # float16 means
    if variant == "deformed":
        free = avatar.graph.field.bound_splats().triangle < 0
        moved = (frame.splats.means[free] - avatar.graph.field.bound_splats().means[free])
        assert float(moved.abs().max()) > 1e-3  # the deformer matters at this scale
    psnr = _psnr(image, rgb)
    side_truth = _framework_view(avatar, code, seat=4)[0]["rgb"].clamp(0, 1).numpy()
    print(f"{variant}: page vs rasteriser {psnr:.1f} dB, another seat "
          f"{_psnr(side, side_truth):.1f} dB ({SIZE}x{SIZE})")
    assert psnr >= MIN_PSNR and _psnr(side, side_truth) >= MIN_PSNR
    assert _psnr(as_quads, image) > 60
    other = _framework_view(avatar, -code)[0]["rgb"].clamp(0, 1).numpy()
    assert _psnr(image, other) < psnr - 10  # another code is another image: the code arrives


def test_export_refuses_a_deformer_whose_graph_does_not_match_its_module(packages, tmp_path):
    from framework.inference.web.package import export_web

    avatar = packages[1]["deformed"]
    deformer = avatar.graph.deformer
    honest = deformer.frame_warp

    class Diverging(torch.nn.Module):  # the traced graph (is_compiling) and eager differ
        def __init__(self, points):
            super().__init__()
            self.inner = honest(points)

        def forward(self, code):
            moved = self.inner(code)
            return moved + 0.01 if torch.compiler.is_compiling() else moved

    deformer.frame_warp = Diverging
    try:
        with pytest.raises(ConfigError, match="deformer's ONNX graph does not match its module"):
            export_web(avatar, tmp_path / "pkg")
    finally:
        del deformer.frame_warp
    assert not (tmp_path / "pkg").exists()


@pytest.mark.parametrize("damage, reason", [
    (lambda m: m["splats"].update(count=3), "splat_means must have shape [3, 3]"),
    (lambda m: m["splats"].update(sh_k=7), "expected an integer in [1, 4]"),
    (lambda m: m["deformer"].update(points=5), "the deformer moves 5 points"),
    (lambda m: m.update(kind="voxels"), "manifest field kind is str"),
    (lambda m: m.pop("deformer"), "the manifest lacks deformer"),
])
def test_a_damaged_splat_manifest_is_refused_in_one_line(packages, tmp_path, damage, reason):
    import json
    import shutil

    from framework.inference.web.package import read_package

    copy = shutil.copytree(packages[0] / "deformed", tmp_path / "copy")
    manifest = json.loads((copy / "manifest.json").read_text())
    damage(manifest)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match=reason.replace("[", r"\[").replace("]", r"\]")):
        read_package(copy)


def test_a_replaced_deformer_graph_is_refused(packages, tmp_path):
    import hashlib
    import json
    import shutil

    from framework.inference.web.package import read_package

    copy = shutil.copytree(packages[0] / "deformed", tmp_path / "copy")
    junk = b"not an onnx graph" * 10
    (copy / "deformer_onnx.bin").write_bytes(junk)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["files"]["deformer_onnx"].update(shape=[len(junk)], bytes=len(junk),
                                              sha256=hashlib.sha256(junk).hexdigest())
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="the deformer graph does not load or run"):
        read_package(copy)


def test_the_page_checks_a_splat_package_itself(packages, tmp_path):
    """A server that hands the page a package altered after its own check (a consistent
    digest, a triangle outside the mesh): the page refuses it at that seat, in one line."""
    import hashlib
    import json
    import shutil

    from framework.inference.web.server import serving
    from tests.browser import browser, page_until

    bad = shutil.copytree(packages[0] / "rigid", tmp_path / "bad")
    with serving(bad) as url, browser() as context:
        triangle = np.frombuffer((bad / "splat_triangle.bin").read_bytes(), "<i4").copy()
        triangle[0] = 1 << 20
        (bad / "splat_triangle.bin").write_bytes(triangle.tobytes())
        manifest = json.loads((bad / "manifest.json").read_text())
        manifest["files"]["splat_triangle"]["sha256"] = hashlib.sha256(
            triangle.tobytes()).hexdigest()
        (bad / "manifest.json").write_text(json.dumps(manifest))
        page = context.new_page()
        page.goto(url)
        error = page_until(page, "() => window.roundtable.error", "the refusal")
    assert error == "splat_triangle names a triangle outside the mesh"
