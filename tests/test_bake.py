"""The baked field (plugins/fields/baked.py) and baking (framework/training/bake.py)."""

from __future__ import annotations

import math
import shutil

import pytest
import torch

from framework.core.errors import ConfigError, InputError
from tests.conftest import run_killed


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny trained avatar and its bake (a few distillation steps)."""
    from tests.tiny_avatar import bake_tiny, train_tiny_avatar

    root = tmp_path_factory.mktemp("bake")
    checkpoint = train_tiny_avatar(root)
    report = bake_tiny(checkpoint, root / "baked.pt")
    return checkpoint, root / "baked.pt", report


def _field(resolution=4, feature_dim=2, code_dim=0):
    from framework.core import registry
    from framework.core.discovery import load_plugins

    load_plugins()
    aabb = torch.tensor([-1.0, -1.0, -1.0, 1.0, 1.0, 1.0])
    return registry.build("field", {"name": "baked", "resolution": resolution,
                                    "feature_dim": feature_dim, "color_hidden_dim": 4},
                          where="field", aabb=aabb, code_dim=code_dim)


def render(avatar, K, c2h, size, code, **options):
    from framework.core.config import InferenceConfig

    renderer = avatar.renderer(InferenceConfig(**options))
    return renderer.render_view(K, c2h, size, size, renderer.prepare(code))


def _view(avatar, size):
    from framework.geometry.cameras import round_table_seats

    K, c2h = round_table_seats(6, 0.6, 0.0, 30.0, (size, size))[1]
    return (torch.as_tensor(K, dtype=torch.float32), torch.as_tensor(c2h, dtype=torch.float32),
            avatar.normalise(torch.zeros(avatar.graph.code_dim)))


def test_trilinear_lookup_reproduces_a_linear_field_exactly():
    """Trilinear interpolation is exact for affine functions: store one at every vertex."""
    field = _field(resolution=5, feature_dim=2)
    n = field.res + 1
    vertices = torch.arange(n ** 3)
    p = field.vertex_points(vertices)
    affine = lambda x: torch.stack([x @ torch.tensor([0.3, -1.2, 2.0]) + 0.5,  # noqa: E731
                                    x[:, 0] - x[:, 2]], dim=1)
    field.set_tables(vertices, torch.zeros(n ** 3), affine(p))
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    sigma, features = field.lookup(x)
    torch.testing.assert_close(features, affine(x), atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(sigma, torch.ones(500))  # trunc_exp(0)


def test_unstored_space_is_empty_and_stored_cells_are_not():
    field = _field(resolution=4)
    n = field.res + 1
    corner = torch.tensor([0, 1, n, n + 1, n * n, n * n + 1, n * n + n, n * n + n + 1])
    field.set_tables(corner, torch.full((8,), 2.0), torch.ones(8, 2))
    inside = torch.tensor([[-0.9, -0.9, -0.9]])  # in cell (0, 0, 0): all corners stored
    outside = torch.tensor([[0.6, 0.6, 0.6]])  # a cell with no stored vertex
    assert field.density(inside).item() == pytest.approx(math.exp(2.0), rel=1e-5)
    assert field.density(outside).item() < 1e-10
    assert field.lookup(outside)[1].abs().max().item() == 0.0


def test_bad_config_and_shapes_fail_clearly():
    with pytest.raises(ConfigError, match="bake_version"):
        _field().Config(name="baked", bake_version=99)
    with pytest.raises(ConfigError, match="resolution"):
        _field().Config(name="baked", resolution=0)
    field = _field()
    with pytest.raises(InputError, match="baked field x"):
        field.lookup(torch.zeros(4, 2))
    with pytest.raises(InputError, match="NaN"):
        field.density(torch.full((2, 3), float("nan")))
    with pytest.raises(InputError, match="baked features"):
        field.set_tables(torch.arange(3), torch.zeros(3), torch.zeros(3, 5))


def test_bake_round_trip_loads_as_a_checkpoint(tiny):
    from framework.core.config import BakeConfig
    from framework.rendering.avatar import load_avatar
    from plugins.fields.baked import BakedField

    checkpoint, baked_path, report = tiny
    baked = load_avatar(baked_path)
    assert isinstance(baked.graph.field, BakedField)
    assert baked.graph.field.stored_vertices == report.vertices > 0
    assert report.cells <= 24 ** 3
    original = load_avatar(checkpoint)
    # everything but the field is the trained avatar's, less the cells the pruning emptied,
    # with the bake's own early termination (bake.prune_weight, bake.early_stop_eps defaults)
    kept, before = baked.graph.sampler.occupied, original.graph.sampler.occupied
    assert not (kept & ~before).any()
    assert (report.occupied_before, report.occupied_after) == (int(before.sum()),
                                                               int(kept.sum()))
    assert baked.graph.sampler.early_stop_eps == BakeConfig().early_stop_eps
    torch.testing.assert_close(baked.expression_std, original.expression_std)


def test_bad_bake_files_fail_clearly(tiny, tmp_path):
    from framework.core import checkpoint as ckpt
    from framework.rendering.avatar import load_avatar

    _, baked_path, _ = tiny
    broken = tmp_path / "broken.pt"
    broken.write_bytes(baked_path.read_bytes()[:1000])
    with pytest.raises(InputError, match="cannot be read"):
        load_avatar(broken)
    with pytest.raises(InputError, match="does not exist"):
        load_avatar(tmp_path / "missing.pt")
    saved = ckpt.load(baked_path)
    saved["model_config"]["field"]["bake_version"] = 0
    ckpt.save(tmp_path / "old.pt", {k: v for k, v in saved.items()
                                    if k not in ("format", "version")})
    with pytest.raises(ConfigError, match="bake_version=0"):
        load_avatar(tmp_path / "old.pt")


def test_baked_render_is_close_to_the_original(tiny):
    """The bake (sampled from the field, barely fine-tuned) renders the trained avatar's image
    within a PSNR bound; samples per ray are the same occupancy grid's."""
    from framework.rendering.avatar import load_avatar

    checkpoint, baked_path, _ = tiny
    a, b = load_avatar(checkpoint), load_avatar(baked_path)
    K, c2h, code = _view(a, 32)
    ra, rb = (render(x, K, c2h, 32, code) for x in (a, b))
    mse = torch.mean((ra["rgb"] - rb["rgb"]) ** 2).item()
    assert 10 * math.log10(1 / max(mse, 1e-12)) > 30.0
    assert (rb["opacity"] - ra["opacity"]).abs().mean().item() < 0.02


def test_bake_needs_a_bakeable_field(tiny):
    """Only a SplitField with a code-free density bakes; the colour head is shared, not copied."""
    from framework.rendering.avatar import load_avatar
    from framework.training.bake import bake_graph
    from plugins.fields.baked import BakedField

    avatar = load_avatar(tiny[0])
    graph, codes = avatar.graph, torch.zeros(1, avatar.graph.code_dim)
    baked, _ = bake_graph(graph, codes, 8, target="baked")
    assert baked.color_head is graph.field.color_head
    with pytest.raises(ConfigError, match="geometry/colour split"):
        graph.field = baked
        bake_graph(graph, codes, 8, target="baked")
    teacher = load_avatar(tiny[0]).graph.field
    teacher.density_depends_on_code = True
    with pytest.raises(ConfigError, match="density_code"):
        BakedField.create_from(teacher, graph.aabb, graph.code_dim, 8, torch.arange(4))




def test_min_thickness_prunes_cells_the_field_leaves_empty(tiny):
    from framework.rendering.avatar import load_avatar
    from framework.training.bake import bake_graph

    avatar = load_avatar(tiny[0])
    codes = avatar.normalise(torch.zeros(1, avatar.graph.code_dim))
    _, every = bake_graph(avatar.graph, codes, 12, min_thickness=0.0, target="baked")
    _, some = bake_graph(avatar.graph, codes, 12, min_thickness=0.05, target="baked")
    empty, none = bake_graph(avatar.graph, codes, 12, min_thickness=1e9, target="baked")
    assert every >= some and none == 0 and empty.stored_vertices == 0
    assert empty.density(torch.zeros(5, 3)).max().item() < 1e-10


def test_a_bake_killed_midway_keeps_the_previous_bake(tiny, tmp_path):
    """SIGKILL while the checkpoint is half written: the previous bake still loads, unchanged,
    and the next bake succeeds and leaves no temporaries."""
    from framework.core import checkpoint as ckpt
    from tests.tiny_avatar import bake_tiny

    trained, baked, _ = tiny
    output = tmp_path / "baked.pt"
    shutil.copy(baked, output)
    run_killed(f"from tests.tiny_avatar import bake_tiny\n"
               f"bake_tiny({str(trained)!r}, {str(output)!r}, steps=0, resolution=8)",
               "torch:save", path_arg=1)
    assert [p.name for p in tmp_path.iterdir()] != ["baked.pt"]  # the half-written temporary
    assert output.read_bytes() == baked.read_bytes() and ckpt.load(output)
    bake_tiny(trained, output, steps=0, resolution=8)
    assert ckpt.load(output)["model_config"]["field"]["resolution"] == 8
    assert [p.name for p in tmp_path.iterdir()] == ["baked.pt"]


def test_visibility_pruning_drops_only_cells_no_training_pixel_weighs(tiny, tmp_path):
    """``seen_cells`` is 0 outside the occupied cells and in [0, 1]; a bake with
    ``prune_weight`` keeps only occupied cells, fewer of them, and fewer stored vertices,
    renders the training views nearly as the unpruned bake, and carries its
    ``early_stop_eps`` into the baked avatar."""
    from framework.core.config import InferenceConfig
    from framework.rendering.avatar import load_avatar
    from framework.training.bake import seen_cells
    from framework.rendering.compositing import composite
    from tests.tiny_avatar import bake_tiny

    trained, baked, _ = tiny
    avatar = load_avatar(baked)
    graph, dataset = avatar.graph, avatar.training_dataset()
    codes = avatar.normalise(dataset.tensors("train")["expressions"])
    occupied = graph.sampler.occupancy_grid().occupied.clone()
    seen = seen_cells(graph, dataset, codes, composite, 3, InferenceConfig().warp_grid_res)
    assert seen.shape == occupied.shape and (seen >= 0).all() and (seen <= 1).all()
    assert (seen[~occupied] == 0).all() and (seen[occupied] > 0).any()

    output = tmp_path / "pruned.pt"
    threshold = float(seen[occupied].quantile(0.1))
    report = bake_tiny(trained, output, steps=0, prune_weight=threshold, prune_frames=3,
                       early_stop_eps=0.02)
    pruned = load_avatar(output)
    assert pruned.graph.sampler.occupancy_grid().early_stop_eps == 0.02  # the bake's own rule
    kept = pruned.graph.sampler.occupancy_grid().occupied
    before = load_avatar(trained).graph.sampler.occupancy_grid().occupied
    assert report.occupied_before == int(before.sum()) > report.occupied_after == int(kept.sum())
    assert not (kept & ~before).any()
    bake_tiny(trained, tmp_path / "full.pt", steps=0, prune_weight=0, early_stop_eps=0.02)
    full = load_avatar(tmp_path / "full.pt")  # the same bake, unpruned
    # the tables compacted to the vertices the remaining cells reach
    assert pruned.graph.field.stored_vertices < full.graph.field.stored_vertices
    views = dataset.tensors("train")
    h, w = dataset.image_size
    for i in (0, len(views["images"]) // 2):
        images = []
        for a in (full, pruned):
            r = a.renderer(InferenceConfig())
            images.append(r.render_view(views["intrinsics"][i], views["cameras"][i], h, w,
                                        r.prepare(a.normalise(views["expressions"][i])))["rgb"])
        assert (images[0] - images[1]).abs().mean() < 0.01


def test_visibility_counts_the_seats(tiny):
    """The seats of the table see cells the webcam's frames do not: some occupied cells weigh
    more from a seat than from any training frame (issue 33: holes at the seats after
    pruning by the training frames alone), none outside the occupied cells."""
    from framework.core.config import InferenceConfig, RenderConfig
    from framework.geometry.cameras import table_seats
    from framework.rendering.avatar import load_avatar
    from framework.rendering.compositing import composite
    from framework.training.bake import seat_cells, seen_cells

    _, baked, _ = tiny
    avatar = load_avatar(baked)
    graph, dataset = avatar.graph, avatar.training_dataset()
    codes = avatar.normalise(dataset.tensors("train")["expressions"])
    lattice = InferenceConfig().warp_grid_res
    seats = [(K, c2h, 24) for K, c2h in table_seats(RenderConfig(), 24)]
    occupied = graph.sampler.occupancy_grid().occupied
    frames = seen_cells(graph, dataset, codes, composite, 3, lattice)
    from_seats = seat_cells(graph, dataset, codes, composite, 2, lattice, seats)
    assert (from_seats[~occupied] == 0).all() and (from_seats <= 1).all()
    assert (from_seats > frames).any()
