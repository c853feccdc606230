"""task=export and the ONNX Runtime backend: same numbers as PyTorch, same images, clear errors."""

import json
import shutil

import pytest
import torch

from framework.core import registry
from framework.core.config import InferenceConfig
from framework.core.errors import ConfigError, InputError
from framework.inference.onnx_export import OnnxRadiance, read_manifest, use_backend
from framework.rendering.compositing import composite
from tests.conftest import compose
from tests.tiny_avatar import MODEL, train_tiny_avatar


def test_bad_export_paths_fail_clearly(tmp_path):
    with pytest.raises(InputError, match="not found: expected a directory written by task=export"):
        OnnxRadiance(tmp_path / "nowhere")
    (tmp_path / "export.json").write_text("{not json")
    with pytest.raises(InputError, match="export.json is not valid JSON"):
        read_manifest(tmp_path)
    (tmp_path / "export.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(InputError, match="not a Roundtable ONNX export"):
        read_manifest(tmp_path / "export.json")
    (tmp_path / "export.json").write_text(json.dumps({"format": "roundtable-onnx-export",
                                                      "version": 99}))
    with pytest.raises(InputError, match="version 99"):
        read_manifest(tmp_path)
    with pytest.raises(ConfigError, match="inference.backend=.tensorrt.: must be one of torch, onnx"):
        InferenceConfig(backend="tensorrt")
    with pytest.raises(ConfigError, match="backend=onnx needs inference.onnx_model"):
        use_backend(None, InferenceConfig(backend="onnx"))


def test_export_config_is_checked(tmp_path):
    with pytest.raises(ConfigError, match="needs avatar"):
        cfg = compose(["task=export"])
        registry.build("task", cfg.task).run(cfg, tmp_path)
    with pytest.raises(ConfigError, match="export.verify_samples"):
        cfg = compose(["task=export", "avatar=x.pt", "export.verify_samples=0"])
        registry.build("task", cfg.task).run(cfg, tmp_path)


# ------------------------------------------------------- a tiny avatar, exported once

@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    checkpoint = train_tiny_avatar(root)
    cfg = compose(["task=export", f"avatar={checkpoint}", "export.verify_samples=4096",
                   f"export.output={root / 'onnx'}"])
    metrics = registry.build("task", cfg.task).run(cfg, root)
    return checkpoint, root / "onnx", metrics


def _avatar(checkpoint):
    from framework.rendering.avatar import load_avatar

    return load_avatar(checkpoint)


@pytest.mark.slow
def test_export_matches_pytorch(exported):
    checkpoint, onnx_dir, metrics = exported
    assert sorted(p.name for p in onnx_dir.iterdir()) == \
        ["density.onnx", "export.json", "frame.onnx", "radiance.onnx"]
    assert metrics["samples"] == 4096
    assert metrics["rgb_max_abs_diff"] < 1e-5 and metrics["sigma_max_rel_diff"] < 1e-5
    manifest = json.loads((onnx_dir / "export.json").read_text())
    assert manifest["verification"]["rgb_max_abs_diff"] == metrics["rgb_max_abs_diff"]
    # the sample axis is dynamic: odd sizes, one sample, none
    avatar = _avatar(checkpoint)
    graph, backend = avatar.graph, OnnxRadiance(onnx_dir, chunk=5)  # chunking is exercised too
    g = torch.Generator().manual_seed(3)
    code = torch.randn(graph.code_dim, generator=g)
    for n in (0, 1, 17):
        x = (torch.rand(n, 3, generator=g) - 0.5) * 0.2
        dirs = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
        codes = code.expand(n, -1)
        with torch.no_grad():
            sigma, rgb, _ = graph.radiance(x, dirs, codes, graph.prepare(code))
        state = backend.frame_state(code)
        sigma_o, rgb_o = backend.radiance(x, dirs, codes, state)
        assert sigma_o.shape == (n,) and rgb_o.shape == (n, 3)
        torch.testing.assert_close(sigma_o, sigma, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(rgb_o, rgb, atol=1e-5, rtol=0)
        torch.testing.assert_close(backend.density(x, codes, state), sigma_o, atol=1e-6,
                                   rtol=1e-6)
    # the per-sample graphs take the frame's state: without it the call is refused
    with pytest.raises(InputError, match="frame_state"):
        backend.radiance(x, dirs, codes, None)
    with pytest.raises(InputError, match="NaN"):
        backend.radiance(x * float("nan"), dirs, codes, state)


@pytest.mark.slow
def test_onnx_render_path_gives_the_torch_image(exported):
    from framework.geometry.cameras import round_table_seats

    checkpoint, onnx_dir, _ = exported
    avatar = _avatar(checkpoint)
    K, c2h = (torch.as_tensor(m, dtype=torch.float32)
              for m in round_table_seats(6, 0.6, 0.0, 30.0, (20, 20))[2])
    code = avatar.normalise(torch.zeros(avatar.graph.code_dim))
    def view():
        renderer = avatar.renderer(InferenceConfig())
        return renderer.render_view(K, c2h, 20, 20, renderer.prepare(code))

    torch_view = view()
    use_backend(avatar, InferenceConfig(backend="onnx", onnx_model=str(onnx_dir)))
    onnx_view = view()
    assert torch_view["opacity"].max() > 0.01  # something is there to compare
    torch.testing.assert_close(onnx_view["rgb"], torch_view["rgb"], atol=1e-4, rtol=0)
    torch.testing.assert_close(onnx_view["samples_per_ray"], torch_view["samples_per_ray"])
    with pytest.raises(ConfigError, match="no radiance backend"):
        from framework.geometry.cameras import pixel_rays

        rays = pixel_rays(K, c2h, 2, 2, aabb=avatar.graph.aabb)
        avatar.graph.render_rays(rays, code.expand(4, -1), True, avatar.background,
                                 compositor=composite)
    use_backend(avatar, InferenceConfig())
    assert avatar.graph.backend is None


@pytest.mark.slow
def test_export_of_other_weights_is_refused(exported):
    checkpoint, onnx_dir, _ = exported
    avatar = _avatar(checkpoint)
    with torch.no_grad():
        next(avatar.graph.field.parameters()).add_(1e-3)
    with pytest.raises(InputError, match="made from other weights"):
        use_backend(avatar, InferenceConfig(backend="onnx", onnx_model=str(onnx_dir)))


@pytest.mark.slow
def test_offset_deformer_exports_its_frame_state(tmp_path):
    """``offset``'s per-frame state (its code's first-layer features) is exported as its own
    graph, like dq_grid's node transforms; the per-sample graph matches PyTorch."""
    from framework.inference.onnx_export import export_onnx
    from framework.rendering.graph import AvatarGraph

    cfg = compose([o for o in MODEL if not o.startswith("deformer.")]
                  + ["deformer=offset", "deformer.width=16"])
    aabb = torch.tensor([-0.1, -0.1, -0.1, 0.1, 0.1, 0.1])
    graph = AvatarGraph(cfg, aabb, code_dim=3)
    with torch.no_grad():  # a deformation that is not the identity
        graph.deformer.mlp.out.weight.normal_(0, 0.1)
    report = export_onnx(graph, tmp_path, verify_samples=2048)
    assert (tmp_path / "frame.onnx").exists()
    assert report["rgb_max_abs_diff"] < 1e-5 and report["sigma_max_rel_diff"] < 1e-5


def test_an_export_killed_midway_keeps_the_previous_export(exported, tmp_path):
    """SIGKILL while radiance.onnx is half written: the previous export is whole (the same
    files, still loadable), the next export succeeds and leaves no temporaries."""
    from framework.inference.onnx_export import export_onnx
    from tests.conftest import run_killed

    checkpoint, onnx_dir, _ = exported
    out = tmp_path / "onnx"
    shutil.copytree(onnx_dir, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    run_killed(f"from framework.rendering.avatar import load_avatar\n"
               f"from framework.inference.onnx_export import export_onnx\n"
               f"export_onnx(load_avatar({str(checkpoint)!r}).graph, {str(out)!r}, 256)",
               "framework.inference.onnx_export:export_module", path_arg=3)
    assert len(list(tmp_path.iterdir())) == 2  # the export and the killed writer's temporary
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    OnnxRadiance(out)
    export_onnx(_avatar(checkpoint).graph, out, 256)
    assert [p.name for p in tmp_path.iterdir()] == ["onnx"]
    assert read_manifest(out)[1]["verification"]["samples"] == 256
    OnnxRadiance(out)


def test_export_refuses_to_replace_a_folder_that_is_not_an_export(exported, tmp_path):
    from framework.inference.onnx_export import export_onnx

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="is not a Roundtable ONNX export; refusing"):
        export_onnx(_avatar(exported[0]).graph, tmp_path, 256)
    assert (tmp_path / "notes.txt").read_text() == "mine"


# ------------------------------------------- an export is untrusted: every file verified

def _foreign(onnx_dir, out, names=("radiance.onnx", "density.onnx", "frame.onnx")):
    """``out``: a copy of ``onnx_dir`` whose ``names`` are another avatar's graphs (the same
    structure, other weights: noise on every weight tensor), as another export would hold."""
    import numpy as np
    import onnx
    from onnx import numpy_helper

    shutil.copytree(onnx_dir, out)
    rng = np.random.default_rng(1)
    for name in names:
        model = onnx.load(str(out / name))
        for init in model.graph.initializer:
            array = numpy_helper.to_array(init)
            if array.dtype == np.float32 and array.size >= 16:
                init.CopyFrom(numpy_helper.from_array(
                    (array + rng.normal(0, 0.2, array.shape)).astype(np.float32), init.name))
        onnx.save(model, str(out / name))
    return out


def _rewrite_manifest(root, **changes):
    """Rewrite ``export.json`` as a forger would: ``changes`` applied, file digests recomputed."""
    import hashlib

    manifest = json.loads((root / "export.json").read_text())
    manifest["files"] = {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
                         for p in root.glob("*.onnx")}
    manifest.update(changes)
    (root / "export.json").write_text(json.dumps(manifest))


def _use(checkpoint, root):
    use_backend(_avatar(checkpoint), InferenceConfig(backend="onnx", onnx_model=str(root)))


@pytest.mark.slow
def test_graphs_copied_from_another_export_are_refused(exported, tmp_path):
    """Issue 21.1: another avatar's radiance.onnx (or all three graphs) under this avatar's
    export.json, whose fingerprint matches the checkpoint, are refused by their digests."""
    checkpoint, onnx_dir, _ = exported
    _use(checkpoint, onnx_dir)  # the genuine export is accepted
    for names in (["radiance.onnx"], ["radiance.onnx", "density.onnx", "frame.onnx"]):
        root = _foreign(onnx_dir, tmp_path / "+".join(names), names)
        with pytest.raises(InputError, match=f"{names[0]} does not match the digest in its "
                                             "export.json"):
            _use(checkpoint, root)


@pytest.mark.slow
def test_an_export_whose_manifest_was_forged_to_match_is_refused(exported, tmp_path):
    """Issue 21.1: another avatar's whole export, its export.json's fingerprint (and digests)
    rewritten to match this checkpoint: the graphs do not compute the checkpoint's radiance."""
    checkpoint, onnx_dir, _ = exported
    root = _foreign(onnx_dir, tmp_path / "other")
    _rewrite_manifest(root)
    with pytest.raises(InputError, match="does not compute this checkpoint's radiance"):
        _use(checkpoint, root)


@pytest.mark.slow
def test_a_graph_in_place_of_another_is_named(exported, tmp_path):
    """Issue 21.11: density.onnx saved as radiance.onnx (digests recomputed) is one line that
    says what the file gives, not an ONNX Runtime traceback."""
    checkpoint, onnx_dir, _ = exported
    root = tmp_path / "swapped"
    shutil.copytree(onnx_dir, root)
    shutil.copyfile(root / "density.onnx", root / "radiance.onnx")
    _rewrite_manifest(root)
    with pytest.raises(InputError, match=r"radiance.onnx is not an export's radiance.onnx: it "
                                         r"takes .* and gives \['sigma'\]"):
        _use(checkpoint, root)


@pytest.mark.parametrize("change, field", [
    ({"code_dim": "3"}, "code_dim"), ({"frame_state": None}, "frame_state"),
    ({"aabb": [0, 0, 0, 1, 1]}, "aabb"), ({"aabb": [0, 0, 0, 1, 1, float("inf")]}, "aabb"),
    ({"fingerprint": 7}, "fingerprint"), ({"files": {"radiance.onnx": "x"}}, "files"),
    ({"files": None}, "files")])
def test_a_manifest_field_of_the_wrong_type_or_missing_is_named(tmp_path, change, field):
    """Issue 21.11: export.json with a wrong type or a missing key names the key."""
    manifest = {"format": "roundtable-onnx-export", "version": 2, "code_dim": 3,
                "aabb": [0, 0, 0, 1, 1, 1], "frame_state": False, "fingerprint": "ab",
                "files": {"radiance.onnx": "a", "density.onnx": "b"}}
    read_manifest(_write(tmp_path / "ok", manifest))
    for broken in ({**manifest, **change}, {k: v for k, v in manifest.items() if k != field}):
        with pytest.raises(InputError, match=f"is damaged: {field} is"):
            read_manifest(_write(tmp_path / "bad", broken))


def _write(root, manifest):
    root.mkdir(exist_ok=True)
    (root / "export.json").write_text(json.dumps(manifest))
    return root
