"""Per-frame refinement (plugins/refiners/per_frame.py): the exp map, the zero-mean gauge, the
appearance affine, priors, and the refiner through the checkpoint round trip."""

import pytest
import torch

from framework.core.errors import ConfigError
from framework.geometry.rigid import is_rigid
from framework.training.trainer import Trainer
from plugins.refiners.per_frame import FullRefiner, PoseRefiner, se3_exp
from tests.sphere_dataset import make_cfg


def test_se3_exp_is_the_identity_at_zero_and_rigid_elsewhere():
    assert torch.allclose(se3_exp(torch.zeros(3, 6, dtype=torch.float64)),
                          torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    T = se3_exp(torch.randn(5, 6, dtype=torch.float64))
    assert is_rigid(T.detach().numpy())


def test_se3_exp_rotation_part_is_rodrigues():
    from scipy.spatial.transform import Rotation

    w = torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64)
    T = se3_exp(torch.cat([w, torch.zeros(1, 3, dtype=torch.float64)], 1))
    assert torch.allclose(T[0, :3, :3], torch.from_numpy(Rotation.from_rotvec(w[0]).as_matrix()))
    assert torch.allclose(T[0, :3, 3], torch.zeros(3, dtype=torch.float64))
    t = torch.tensor([[0.0, 0.0, 0.0, 0.01, -0.02, 0.03]], dtype=torch.float64)
    assert torch.allclose(se3_exp(t)[0, :3, 3], t[0, 3:])  # no rotation: V = I


@pytest.mark.parametrize("scale", [0.0, 1e-3, 0.5])
def test_se3_exp_gradient_matches_finite_differences(scale):
    xi = (torch.randn(3, 6, dtype=torch.float64) * scale).requires_grad_(True)
    assert torch.autograd.gradcheck(se3_exp, (xi,))


def _refiner(cls=FullRefiner, frames=6, code_dim=3, **changes):
    return cls(cls.Config(name="full", **changes), frames=frames, code_dim=code_dim)


def test_corrections_are_zero_mean_over_the_clip():
    r = _refiner()
    with torch.no_grad():
        r.xi.normal_()
        r.code_offset.normal_()
        r.affine.normal_()
    assert torch.allclose(r.pose_corrections().mean(0), torch.zeros(6), atol=1e-6)
    codes = torch.zeros(6, 3)
    assert torch.allclose(r.codes(torch.arange(6), codes).mean(0), torch.zeros(3), atol=1e-6)
    c2h = torch.eye(4).expand(6, 4, 4).clone()
    assert is_rigid(r.cameras(torch.arange(6), c2h).detach().numpy())


def test_untrained_refiner_changes_nothing_and_costs_nothing():
    r = _refiner()
    frame = torch.tensor([0, 3, 5])
    c2h = torch.eye(4).expand(3, 4, 4).clone()
    c2h[:, 2, 3] = -0.5
    assert torch.allclose(r.cameras(frame, c2h), c2h)
    rgb, opacity, bg = torch.rand(3, 3), torch.rand(3), torch.tensor([0.2, 0.3, 0.4])
    assert torch.allclose(r.appearance(frame, rgb, opacity, bg), rgb)
    assert float(r.prior_loss().detach()) == 0.0


def test_appearance_changes_the_avatar_not_the_background():
    r = _refiner(frames=2)
    with torch.no_grad():
        r.affine[0, :, 3] = 0.1  # frame 0 brighter, frame 1 darker (zero mean)
    bg = torch.tensor([0.2, 0.3, 0.4])
    empty = r.appearance(torch.tensor([0, 1]), bg.expand(2, 3), torch.zeros(2), bg)
    assert torch.allclose(empty, bg.expand(2, 3))
    opaque = r.appearance(torch.tensor([0, 1]), torch.full((2, 3), 0.5), torch.ones(2), bg)
    assert torch.allclose(opaque[:, 0], torch.tensor([0.55, 0.45]))


def test_only_the_switched_on_corrections_learn():
    r = _refiner(PoseRefiner)
    groups = r.param_groups(0.01)
    assert [g["params"][0] is r.xi for g in groups] == [True]
    assert groups[0]["lr"] == pytest.approx(0.01 * r.cfg.pose_lr)
    assert not r.code_offset.requires_grad and not r.affine.requires_grad


def test_refiner_through_the_checkpoint_round_trip(sphere, tmp_path):
    cfg = make_cfg(sphere, tmp_path, "train.steps=3", "refiner=full", "refiner.start_step=0")
    trainer = Trainer(cfg, sphere, tmp_path, "cpu")
    metrics = trainer.run()
    assert (tmp_path / "refinement.png").is_file()
    assert metrics["refine_rotation_deg_mean"] > 0  # three steps moved the cameras a little
    state = {k: v.clone() for k, v in trainer.refiner.state_dict().items()}
    again = Trainer(make_cfg(sphere, tmp_path, "train.steps=3", "refiner=full",
                             "refiner.start_step=0", "train.resume=true"), sphere, tmp_path, "cpu")
    again.resume()
    for k, v in again.refiner.state_dict().items():
        assert torch.equal(v, state[k]), k
    other = Trainer(make_cfg(sphere, tmp_path, "train.steps=3", "refiner=pose",
                             "train.resume=true"), sphere, tmp_path, "cpu")
    with pytest.raises(ConfigError, match="refiner"):
        other.resume()


def test_pose_refinement_learns_from_its_start_step(sphere, tmp_path):
    cfg = make_cfg(sphere, tmp_path, "train.steps=4", "refiner=pose", "refiner.start_step=2")
    trainer = Trainer(cfg, sphere, tmp_path, "cpu")
    for _ in range(2):
        trainer.train_step()
        assert trainer.refiner.xi.grad is None and not trainer.refiner.xi.any()
    trainer.train_step()
    assert trainer.refiner.xi.grad is not None and trainer.refiner.xi.grad.abs().sum() > 0
    assert trainer.refiner.xi.any()
