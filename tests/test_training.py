"""The train graph on a tiny analytic scene: it learns, resumes exactly, stops on NaN cleanly."""

import json
import re
from pathlib import Path

import pytest
import torch
from omegaconf import open_dict

from framework.core import checkpoint
from framework.rendering.avatar import load_avatar
from framework.data.dataset import Dataset
from framework.core.errors import InputError
from framework.inference.evaluation import evaluate
from framework.training.trainer import Trainer, TrainingDiverged, farthest_codes
from tests.sphere_dataset import make_cfg


def _evaluate(checkpoint, dataset, out):
    from framework.core.config import InferenceConfig

    avatar = load_avatar(checkpoint)
    return evaluate(avatar, avatar.renderer(InferenceConfig()), dataset, out)


def test_training_beats_an_untrained_field_on_held_out_frames(sphere, tmp_path):
    cfg = make_cfg(sphere, tmp_path, "train.steps=150")
    trainer = Trainer(cfg, sphere, tmp_path, "cpu")
    trainer.save()
    untrained = _evaluate(trainer.ckpt_path, sphere, tmp_path / "before")
    first = trainer.train_step()["loss"]
    metrics = trainer.run()
    trained = _evaluate(trainer.ckpt_path, sphere, tmp_path / "after")
    assert metrics["train_steps"] == 150
    assert metrics["train_loss"] < 0.5 * first
    assert trained["psnr_val"] > untrained["psnr_val"] + 5
    assert trained["psnr_val"] > 20.0  # an empty or grey field scores ~10-14 dB here
    assert 0 < trained["samples_per_ray"] < 64
    assert (tmp_path / "after" / "eval_val.png").is_file()


def test_resume_continues_exactly(sphere, tmp_path):
    cfg = make_cfg(sphere, tmp_path, "train.steps=30")
    straight = Trainer(cfg, sphere, tmp_path, "cpu")
    for _ in range(10):
        straight.train_step()
    straight.save()
    expected = [straight.train_step()["loss"] for _ in range(8)]

    with open_dict(cfg):
        cfg.train.resume = True
    resumed = Trainer(cfg, sphere, tmp_path, "cpu")
    resumed.resume()
    assert resumed.step == 10
    got = [resumed.train_step()["loss"] for _ in range(8)]
    assert got == pytest.approx(expected, abs=1e-6, rel=0)


def test_nan_loss_stops_cleanly_and_keeps_the_checkpoint(sphere, tmp_path, monkeypatch):
    cfg = make_cfg(sphere, tmp_path, "train.steps=40", "train.checkpoint_every=5")
    trainer = Trainer(cfg, sphere, tmp_path, "cpu")
    real_mse = torch.nn.functional.mse_loss

    def poisoned(a, b, *args, **kwargs):
        value = real_mse(a, b, *args, **kwargs)
        return value * float("nan") if trainer.step >= 12 else value

    monkeypatch.setattr("framework.training.trainer.F.mse_loss", poisoned)
    with pytest.raises(TrainingDiverged, match="loss became nan at step 12"):
        trainer.run()
    saved = checkpoint.load(trainer.ckpt_path)
    assert saved["step"] == 10
    assert all(torch.isfinite(v).all() for v in saved["model"].values() if v.is_floating_point())


def test_resuming_under_another_model_config_fails_clearly(sphere, tmp_path):
    trainer = Trainer(make_cfg(sphere, tmp_path, "train.steps=2"), sphere, tmp_path, "cpu")
    trainer.save()
    other = make_cfg(sphere, tmp_path, "train.resume=true", "field.hidden_dim=16")
    with pytest.raises(InputError, match=r"another model config \(differs in field.hidden_dim"):
        Trainer(other, sphere, tmp_path, "cpu").run()


def _garbage_in_weights(path: Path) -> None:
    """Overwrite the first values of a weight tensor in the file's bytes with 3.4e38: torch.load
    checks no CRC, so only the digest can tell."""
    weights = torch.load(path, weights_only=True)["model"]
    name = next(k for k, v in weights.items() if v.is_floating_point() and v.numel() >= 8
                and v.abs().sum() > 0)
    data = path.read_bytes()
    original = weights[name].reshape(-1)[:8].numpy().tobytes()
    assert data.count(original) == 1
    path.write_bytes(data.replace(original, torch.full((8,), 3.4e38).numpy().tobytes()))


def _resave(path: Path, edit) -> None:
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)


def _nan_with_a_valid_digest(payload) -> None:
    next(v for v in payload["model"].values() if v.is_floating_point()).reshape(-1)[0] = \
        float("nan")
    payload["digest"] = checkpoint.digest(payload)


def _valid_digest(edit):
    """``edit``, then the digest of the edited payload (damage a reader must find itself)."""
    def apply(payload) -> None:
        edit(payload)
        payload["digest"] = checkpoint.digest(payload)
    return apply


class _NotAllowed:
    pass


@pytest.mark.parametrize("damage, message", [
    (lambda p: p.write_bytes(b"not a checkpoint"), "is not a Roundtable checkpoint"),
    (lambda p: p.write_bytes(p.read_bytes()[:len(p.read_bytes()) // 2]), "cannot be read"),
    (lambda p: torch.save({"format": "roundtable-checkpoint", "x": _NotAllowed()}, p),
     "is not a Roundtable checkpoint: it is damaged or holds pickled Python objects"),
    (_garbage_in_weights, "is damaged: its contents do not match the digest"),
    (lambda p: _resave(p, lambda c: c["model_config"]["field"].update(hidden_dim=8)),
     "is damaged: its contents do not match the digest"),
    (lambda p: _resave(p, _nan_with_a_valid_digest),  # the model's aabb is the payload's
     r"holds NaN/inf values \(payload\['model'\]|aabb is a tensor \[6\] of torch.float32, "
     "expected 6 finite"),
    # issue 32: the finiteness check covered the model's weights only; a refiner nobody
    # registered was evaluated with rc 0
    (lambda p: _resave(p, _valid_digest(lambda c: c.update(refiner={
        **c.get("refiner", {}), "delta": torch.tensor([0.0, float("nan")])}))),
     r"holds NaN/inf values \(payload\['refiner'\]\['delta'\]\)"),
    (lambda p: _resave(p, _valid_digest(lambda c: c.update(refiner_config={"name": "nosuch"}))),
     "refiner_config names refiner 'nosuch', which is not registered; choices: "),
    (lambda p: _resave(p, lambda c: c.update(version=1)), "has format version 1; this "
     "Roundtable reads version 2"),
    (lambda p: p.unlink(), "does not exist"),
])
def test_damaged_checkpoints_fail_naming_the_file(saved, tmp_path, damage, message):
    path = tmp_path / "checkpoint.pt"
    path.write_bytes(saved.read_bytes())
    damage(path)
    with pytest.raises(InputError) as err:
        load_avatar(path)
    assert str(path) in str(err.value) and re.search(message, str(err.value))
    assert "weights_only" not in str(err.value) and "\n" not in str(err.value)


def test_every_frame_held_out_is_refused_before_training(sphere, tmp_path):
    import shutil

    root = tmp_path / "all_val"
    shutil.copytree(sphere.root, root)
    meta = json.loads((root / "dataset.json").read_text())
    for frame in meta["frames"]:
        frame["split"] = "val"
    (root / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match="has no frame in the train split"):
        Trainer(make_cfg(sphere, tmp_path), Dataset.load(root), tmp_path, "cpu")


def test_farthest_codes_cover_the_extremes():
    codes = torch.tensor([[0.0], [0.1], [-0.1], [5.0], [-4.0], [0.05]])
    chosen = farthest_codes(codes, 3)
    # starts nearest the mean (0.175), then the two farthest extremes
    assert chosen.flatten().tolist() == pytest.approx([0.1, 5.0, -4.0])


def test_mirrored_rays_are_the_rays_seen_in_the_sagittal_mirror(sphere):
    from framework.training.trainer import RayBatcher
    from plugins.refiners.per_frame import NoRefiner

    train = sphere.tensors("train")
    aabb = torch.tensor(sphere.scene_aabb, dtype=torch.float32)
    codes = torch.zeros(len(train["images"]), sphere.expression_dim)

    def batch(mirror):
        return RayBatcher(train, codes, aabb, torch.zeros(3), 0.75, 0, seed=3,
                          mirror=mirror).sample(64, NoRefiner(NoRefiner.Config(), 1, 0))

    plain, mirrored = batch(0.0), batch(1.0)
    flip = torch.tensor([-1.0, 1.0, 1.0])
    assert torch.allclose(mirrored.rays.origins, plain.rays.origins * flip)
    assert torch.allclose(mirrored.rays.directions, plain.rays.directions * flip)
    assert torch.equal(mirrored.target, plain.target)
    assert (mirrored.rays.far >= mirrored.rays.near).all()
