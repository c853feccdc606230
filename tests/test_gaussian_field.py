"""``field=gaussians`` (plugins/fields/gaussians.py) in the framework: the graph builds no
encoder or sampler for it, the renderer takes its rasterise path, bound splats follow the
face mesh exactly, densification keeps the cap and the optimiser's state in step, and a
checkpoint round-trips a learned splat count; training runs through the one Trainer and bake
and ONNX export refuse it in one line."""

import math

import pytest
import torch

from framework.core.config import InferenceConfig
from framework.core.contracts import SplatEvidence
from framework.core.errors import ConfigError
from framework.rendering.graph import AvatarGraph
from framework.rendering.renderer import Renderer
from tests.conftest import compose

BOX = torch.tensor([-0.2, -0.2, -0.2, 0.2, 0.2, 0.2])


def graph_of(*overrides, code_dim=2):
    cfg = compose(["field=gaussians", *overrides])
    return AvatarGraph(cfg, BOX, code_dim)


def evidence(mesh=True, shift=(0.0, 0.0, 0.0)):
    """Two triangles of a square in z = 0 and a hull of 100 points; code channel 0 moves the
    mesh by ``shift``, channel 1 does nothing."""
    base = torch.tensor([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.05, 0.05, 0.0], [0.0, 0.05, 0.0]])
    basis = torch.zeros(2, 4, 3)
    basis[0] = torch.tensor(shift)
    points = torch.rand(100, 3) * 0.1 - 0.05
    return SplatEvidence(points=points, surface=points.norm(dim=1) > 0.04, color_at=lambda p: torch.full((len(p), 3), 0.25),
                         cell_size=0.01, mesh_base=base if mesh else None,
                         mesh_basis=basis if mesh else None,
                         triangles=torch.tensor([[0, 1, 2], [0, 2, 3]]) if mesh else None)


def test_the_graph_builds_no_encoder_or_sampler_and_the_renderer_rasterises():
    graph = graph_of("deformer=none")
    assert graph.sampler is None and graph.occupancy_grid() is None and graph.splatted
    assert not any(type(m).__module__.startswith("plugins.encoders") for m in graph.modules())
    graph.field.initialise(evidence())
    renderer = Renderer(graph, torch.zeros(3), InferenceConfig())
    assert renderer.path_report() == "render path rasterise"
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 16], [0, 0, 1]])
    camera = torch.eye(4)
    camera[2, 3] = -0.5  # half a metre in front of the square
    out = renderer.render_view(K, camera, 32, 32, renderer.prepare(torch.zeros(2)))
    assert set(out) == {"rgb", "opacity", "depth", "samples_per_ray"}
    assert out["opacity"].max() > 0.2 and out["samples_per_ray"].max() >= 1
    assert torch.isfinite(out["depth"]).all()


def test_bound_splats_follow_the_mesh_and_free_ones_do_not():
    graph = graph_of("deformer=none", "field.per_triangle=3", "field.free_gaussians=5")
    field = graph.field
    field.initialise(evidence(shift=(0.0, 0.0, 0.1)))
    assert len(field) == 11 and int((field.triangle >= 0).sum()) == 6
    still, moved = graph.splats(torch.zeros(2))[0], graph.splats(torch.tensor([1.0, 0.0]))[0]
    bound = field.triangle >= 0
    torch.testing.assert_close(moved.means[bound] - still.means[bound],
                               torch.tensor([0.0, 0.0, 0.1]).expand(6, 3))
    torch.testing.assert_close(moved.means[~bound], still.means[~bound])
    # a bound splat starts on its triangle: within the square, at z = 0
    assert float(still.means.detach()[bound][:, 2].abs().max()) < 1e-6
    square = still.means.detach()[bound][:, :2]
    assert float(square.min()) >= 0 and float(square.max()) <= 0.05 + 1e-6


def test_bound_splats_turn_with_their_triangle():
    field = graph_of("deformer=none", "field.per_triangle=1", "field.free_gaussians=0").field
    field.initialise(evidence())
    flat = field.splats(None, None)
    turn = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    field.mesh_base = field.mesh_base @ turn.T
    turned = field.splats(None, None)
    torch.testing.assert_close(turned.means, flat.means @ turn.T, atol=1e-6, rtol=0)
    torch.testing.assert_close(turned.rotations, turn @ flat.rotations, atol=1e-6, rtol=0)


def test_densify_clones_splits_prunes_within_the_cap_and_resizes_adam():
    graph = graph_of("deformer=none", "field.per_triangle=0", "field.free_gaussians=40",
                     "field.max_gaussians=50", "field.densify_from=0", "field.densify_every=1",
                     "field.split_scale=0.004")
    field = graph.field
    field.initialise(evidence(mesh=False))
    with torch.no_grad():
        field.log_scales[:20] = math.log(0.002)  # small: cloned
        field.log_scales[20:] = math.log(0.01)  # large: split
        field.opacity_logits[-5:] = -10.0  # faint: pruned
    optimizer = torch.optim.Adam(graph.param_groups(1e-3))
    splats = graph.splats(None)[0]
    (splats.means.sum() + splats.scales.sum() + splats.opacities.sum() + splats.sh.sum() +
     splats.rotations.sum()).backward()
    optimizer.step()
    field.observe(torch.ones(40, 2), torch.ones(40, dtype=torch.bool), size=64)
    assert field.densify(1, optimizer)
    assert len(field) == 50  # 35 survive, 15 of the 35 candidates fit under the cap
    for p in [field.means, field.quats, field.log_scales, field.opacity_logits, field.sh_dc]:
        assert optimizer.state[p]["exp_avg"].shape == p.shape
    assert len(field.triangle) == 50
    optimizer.step()  # Adam runs on the resized state


def test_checkpoint_state_round_trips_a_learned_count():
    graph = graph_of("deformer=none")
    graph.field.initialise(evidence())
    fresh = graph_of("deformer=none")
    assert len(fresh.field) == 0
    fresh.load_state_dict(graph.state_dict())
    a, b = graph.splats(torch.zeros(2))[0], fresh.splats(torch.zeros(2))[0]
    for x, y in zip((a.means, a.rotations, a.scales, a.opacities, a.sh),
                    (b.means, b.rotations, b.scales, b.opacities, b.sh)):
        assert torch.equal(x, y)


def test_a_cap_beyond_the_limit_is_refused_in_one_line():
    with pytest.raises(ConfigError, match="max_gaussians"):
        graph_of("field.max_gaussians=100000000")


def splat_cfg(dataset, out, *extra):
    """A splat field's train config on ``dataset`` checkpointing into ``out``."""
    from omegaconf import open_dict

    cfg = compose(["task=train", "field=gaussians", "deformer=none", "train.max_seconds=0",
                   "train.log_every=50", "train.val_every=1000", "field.densify_from=2",
                   "field.densify_every=2", "field.free_gaussians=300", *extra])
    with open_dict(cfg):
        cfg.train.dataset = str(dataset.root)
        cfg.train.checkpoint = str(out / "checkpoint.pt")
    return cfg


def test_training_runs_through_the_trainer_and_bake_and_export_refuse(sphere, tmp_path):
    from framework.inference.onnx_export import export_onnx
    from framework.rendering.avatar import load_avatar
    from framework.training.trainer import Trainer
    from tests.tiny_avatar import bake_tiny

    cfg = splat_cfg(sphere, tmp_path, "train.steps=6")
    trainer = Trainer(cfg, sphere, tmp_path, "cpu")
    before = trainer.graph.field.means.detach().clone()
    stats = trainer.run()
    assert stats["train_steps"] == 6 and math.isfinite(stats["train_loss"])
    assert not torch.equal(before[:10], trainer.graph.field.means.detach()[:10])
    avatar = load_avatar(trainer.ckpt_path)
    assert len(avatar.graph.field) == len(trainer.graph.field)
    with pytest.raises(ConfigError, match="Gaussian head"):
        bake_tiny(trainer.ckpt_path, tmp_path / "baked.pt")
    with pytest.raises(ConfigError, match="Gaussian head"):
        export_onnx(avatar.graph, tmp_path / "onnx")


def test_resume_continues_exactly(sphere, tmp_path):
    from framework.training.trainer import Trainer

    extra = ["train.checkpoint_every=3", "train.lr_decay_steps=6"]
    one = Trainer(splat_cfg(sphere, tmp_path / "a", "train.steps=6", *extra), sphere,
                  tmp_path / "a", "cpu")
    one.run()
    first = Trainer(splat_cfg(sphere, tmp_path / "b", "train.steps=3", *extra), sphere,
                    tmp_path / "b", "cpu")
    first.run()
    cfg = splat_cfg(sphere, tmp_path / "b", "train.steps=6", "train.resume=true", *extra)
    second = Trainer(cfg, sphere, tmp_path / "b", "cpu")
    second.run()
    for name, p in one.graph.field.named_parameters():
        torch.testing.assert_close(p, dict(second.graph.field.named_parameters())[name],
                                   msg=name)


def test_rasterise_refuses_an_onnx_backend():
    graph = graph_of("deformer=none")
    graph.field.initialise(evidence())
    graph.backend = object()  # any radiance backend: a splat field has no per-sample query
    with pytest.raises(ConfigError, match="cannot render"):
        Renderer(graph, torch.zeros(3), InferenceConfig())


@pytest.mark.parametrize("damage", ["short_quats", "bad_triangle", "over_cap"])
def test_a_damaged_splat_state_is_refused_in_one_line(damage, tmp_path):
    from framework.core import checkpoint

    graph = graph_of("deformer=none", "field.max_gaussians=5000")
    graph.field.initialise(evidence())
    state = graph.state_dict()
    if damage == "short_quats":
        state["field.quats"] = state["field.quats"][:-1]
    elif damage == "bad_triangle":
        state["field.triangle"] = state["field.triangle"].clone().fill_(7)
    else:
        for key, value in list(state.items()):
            if key.startswith("field.") and value.ndim and len(value) == len(graph.field) and \
                    key not in ("field.mesh_base",):
                state[key] = value.repeat((3,) + (1,) * (value.ndim - 1))[:6000]
    from framework.core.errors import InputError

    with pytest.raises(InputError, match="does not fit") as err:
        checkpoint.load_state(tmp_path / "x.pt", graph_of("deformer=none",
                                                          "field.max_gaussians=5000"),
                              state, "model")
    assert "\n" not in str(err.value)


def test_the_face_surface_prior_runs_from_the_frame_and_the_seats(sphere, tmp_path):
    """The sphere has no face mesh: its depth maps are stood in (the sphere's own surface
    distance is not needed -- the step must run and the loss must see the prior)."""
    from types import SimpleNamespace

    from framework.training.face_prior import face_surface_loss
    from framework.training.trainer import Trainer

    trainer = Trainer(splat_cfg(sphere, tmp_path, "train.steps=2"), sphere, tmp_path, "cpu")
    frames, height, width = trainer.train_frames["masks"].shape
    trainer.face_depth = torch.full((frames, height, width), 0.6)
    cameras = trainer.train_frames["cameras"][:, None].repeat(1, 2, 1, 1)
    trainer.seat_depth = SimpleNamespace(views=2, cameras=cameras,
                                         depth=torch.full((frames, 2, height, width), 0.6))
    stats = trainer.train_step()
    assert math.isfinite(stats["loss"])
    # the loss itself: 0 on the surface and opaque, growing off it or where transparent
    target = torch.tensor([[0.5, float("nan")]])
    assert face_surface_loss(torch.tensor([[0.5, 9.0]]), torch.ones(1, 2), target, 0.005) == 0
    assert face_surface_loss(torch.tensor([[0.52, 9.0]]), torch.ones(1, 2), target, 0.005) > 1
    assert face_surface_loss(torch.tensor([[0.5, 9.0]]), torch.zeros(1, 2), target, 0.005) == 1


def test_free_splats_no_training_pixel_reached_are_pruned_and_bound_ones_stay():
    graph = graph_of("deformer=none", "field.per_triangle=2", "field.free_gaussians=10",
                     "field.densify_from=0", "field.densify_every=1", "field.densify_grad=1e9")
    field = graph.field
    field.initialise(evidence())
    optimizer = torch.optim.Adam(graph.param_groups(1e-3))
    bound = (field.triangle >= 0).clone()
    grads = torch.zeros(len(field), 2)
    grads[::2] = 1.0  # every other splat got a gradient at its centre; the rest never did
    field.observe(grads, torch.ones(len(field), dtype=torch.bool), size=64)
    assert field.densify(1, optimizer)
    expected = int((bound | (torch.arange(len(bound)) % 2 == 0)).sum())
    assert len(field) == expected and bool((field.triangle >= 0).sum() == bound.sum())


def test_a_drawn_frame_moves_the_free_splats_as_training_does():
    """At inference the free means' warp is the deformer's frame_warp made once (their
    neighbours found once); the splats equal the training path's, and a moved mean is seen."""
    graph = graph_of("deformer=dq_grid", "field.per_triangle=2", "field.free_gaussians=40")
    graph.field.initialise(evidence())
    out = graph.deformer.mlp.out
    with torch.no_grad():
        out.weight.copy_(torch.randn(out.weight.shape, generator=torch.Generator()
                                     .manual_seed(0)) * 0.1)
    code = torch.tensor([0.7, -1.2])
    trained = graph.splats(code)[0].means.detach()
    with torch.no_grad():
        drawn = graph.splats(code)[0].means
        assert torch.allclose(drawn, trained, atol=1e-6)
        free = int(torch.nonzero(graph.field.triangle < 0)[-1])
        graph.field.means[free] += 0.01  # a free splat moved (training did a step)
        moved = graph.splats(code)[0].means
    assert not torch.allclose(moved[free], drawn[free])
    assert torch.allclose(moved, graph.splats(code)[0].means.detach(), atol=1e-6)
