"""The web avatar package (framework/inference/web/package.py): what is written is what the
framework holds, and a package that is damaged, replaced, renamed or oversized is refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from hypothesis import given, settings
from hypothesis import strategies as st

from framework.core.errors import ConfigError, InputError
from tests.hostile_json import PROPERTY, mutate
from tests.web_avatar import web_baked  # noqa: F401  (the session fixture)


@pytest.fixture(scope="module")
def package(web_baked, tmp_path_factory):  # noqa: F811
    from framework.rendering.avatar import load_avatar
    from framework.inference.web.package import export_web

    out = tmp_path_factory.mktemp("package") / "web"
    metrics = export_web(load_avatar(web_baked), out)
    return web_baked, out, metrics


def test_package_holds_the_baked_grid_within_its_quantisation(package):
    from framework.rendering.avatar import load_avatar
    from framework.inference.web.package import MAX_BYTES, read_package

    baked, folder, metrics = package
    avatar = load_avatar(baked)
    sparse = avatar.graph.field.sparse_grid()
    pkg = read_package(folder)
    assert metrics["package_bytes"] == sum(a.nbytes for a in pkg.arrays.values()) <= MAX_BYTES
    from framework.geometry import grid

    index = grid.vertex_rows(pkg.baked_vertices(), sparse.res)
    assert torch.equal(index, sparse.index)  # the page rebuilds the framework's index exactly
    density = sparse.density.numpy()
    np.testing.assert_allclose(pkg.arrays["density"].astype(np.float32), density,
                               rtol=2 ** -10, atol=1e-4)  # float16
    step = np.asarray(pkg.manifest["baked"]["feature_quant"]["scale"], np.float32)
    error = np.abs(pkg.features() - sparse.features.numpy())
    assert (error <= step / 2 + 1e-6).all() and error[0].max() == 0  # uint8, row 0 empty
    occupancy = avatar.graph.sampler.occupancy_grid()
    occupied = torch.zeros_like(occupancy.occupied)
    occupied[pkg.cells("occupancy", occupancy.res)] = True
    assert torch.equal(occupied, occupancy.occupied)
    assert pkg.manifest["occupancy"]["step"] == pytest.approx(occupancy.step_size)


def _copy(folder, tmp_path):
    import shutil

    return shutil.copytree(folder, tmp_path / "copy")


def _rewrite(copy, edit):
    manifest = json.loads((copy / "manifest.json").read_text())
    edit(manifest)
    (copy / "manifest.json").write_text(json.dumps(manifest))


@pytest.mark.parametrize("damage, reason", [
    (lambda c: (c / "density.bin").write_bytes(bytes(len((c / "density.bin").read_bytes()))),
     "density.bin does not match its SHA-256"),
    (lambda c: (c / "features.bin").write_bytes((c / "features.bin").read_bytes()[:-1]),
     "features.bin has"),
    (lambda c: _rewrite(c, lambda m: m["files"].update(
        {"../../etc/passwd": m["files"]["density"]})), "unknown file '../../etc/passwd'"),
    (lambda c: _rewrite(c, lambda m: m.update(version=7)), "package version 7"),
    (lambda c: _rewrite(c, lambda m: m["baked"].update(rows=3)), "density must have shape [3]"),
    (lambda c: _rewrite(c, lambda m: m["baked"].update(res=20)), "baked_cells must have shape"),
    (lambda c: _rewrite(c, lambda m: m["files"]["occupancy"].update(
        shape=[30 * 2 ** 20], bytes=30 * 2 ** 20)), "over the 20 MiB budget"),
    (lambda c: (c / "manifest.json").write_text("{" * 100), "nests 100 levels"),
    # issue 32: tracebacks, or messages that named nothing
    (lambda c: _rewrite(c, lambda m: m["files"].update(density=["x"])),
     "the manifest's entry for density is list"),
    (lambda c: _rewrite(c, lambda m: m["files"].update(density="x")),
     "the manifest's entry for density is str"),
    (lambda c: _rewrite(c, lambda m: m["occupancy"].update(res="x")),
     'manifest field occupancy.res is str "x"; expected an integer in [1, 1024]'),
    (lambda c: _rewrite(c, lambda m: m["avatar"].update(aabb=[0, 0, float("nan")])),
     "manifest field avatar.aabb is list"),
    (lambda c: _rewrite(c, lambda m: m.update(warp=None)),
     "a deformer without a warp lattice"),
    (lambda c: _rewrite(c, lambda m: m.pop("baked")), "the manifest lacks baked"),
])
def test_a_damaged_or_forged_package_is_refused_in_one_line(package, tmp_path, damage, reason):
    from framework.inference.web.package import read_package

    copy = _copy(package[1], tmp_path)
    damage(copy)
    with pytest.raises(InputError, match=reason.replace("[", r"\[").replace("]", r"\]")):
        read_package(copy)


@settings(PROPERTY, max_examples=30)  # cheap: a copy and a read each
@given(data=st.data())
def test_a_damaged_manifest_loads_or_is_refused_in_one_line(package, tmp_path, data):
    """The property of tests/test_faults.py's dataset.json fuzzing, for the package loader:
    any value replaced or deleted anywhere in the manifest is one line naming the package, or
    the package loads; never a traceback (issue 32: AttributeError, TypeError)."""
    import tempfile

    from framework.inference.web.package import read_package

    copy = _copy(package[1], Path(tempfile.mkdtemp(dir=tmp_path)))
    manifest = json.loads((copy / "manifest.json").read_text())
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):  # the files table, often
        mutate(data, manifest["files"] if data.draw(st.integers(0, 3)) == 3 else manifest)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    try:
        read_package(copy)
    except InputError as err:
        assert "\n" not in str(err) and str(copy) in str(err), err


def test_oversized_package_is_refused_before_writing(package, tmp_path):
    from framework.inference.web.package import write_package

    with pytest.raises(InputError, match="over the 20 MiB budget"):
        write_package({}, {"features": np.zeros(21 * 2 ** 20, np.uint8)}, tmp_path / "big")
    assert not (tmp_path / "big").exists()


def test_export_task_writes_a_package_and_refuses_an_unbaked_checkpoint(package, tmp_path):
    from framework.core import registry
    from tests.conftest import compose

    baked, _, _ = package
    cfg = compose(["task=export", "export.format=web", f"avatar={baked}",
                   f"export.output={tmp_path / 'pkg'}"])
    metrics = registry.build("task", cfg.task).run(cfg, tmp_path)
    assert (tmp_path / "pkg" / "manifest.json").is_file() and metrics["package_files"] > 5
    trained = baked.parent / "train" / "checkpoint.pt"
    cfg = compose(["task=export", "export.format=web", f"avatar={trained}"])
    with pytest.raises(ConfigError, match="needs a baked avatar: run task=bake first"):
        registry.build("task", cfg.task).run(cfg, tmp_path)
