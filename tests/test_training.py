"""The train graph on a tiny analytic scene: it learns, resumes exactly, stops on NaN cleanly."""

from pathlib import Path

import pytest
import torch
from omegaconf import open_dict

from framework.core import checkpoint
from framework.inference.avatar import load_avatar
from framework.data.dataset import Dataset
from framework.core.errors import InputError
from framework.inference.evaluation import evaluate
from framework.training.trainer import Trainer, TrainingDiverged, farthest_codes
from tests.conftest import compose
from tests.sphere_dataset import TINY_MODEL, write_sphere_dataset


@pytest.fixture(scope="module")
def sphere(tmp_path_factory) -> Dataset:
    return Dataset.load(write_sphere_dataset(tmp_path_factory.mktemp("data") / "sphere",
                                            size=24, frames=10))


def make_cfg(dataset: Dataset, out: Path, *extra: str):
    cfg = compose(["task=train", *TINY_MODEL, *extra])
    with open_dict(cfg):
        cfg.train.dataset = str(dataset.root)
        cfg.train.checkpoint = str(out / "checkpoint.pt")
    return cfg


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


def test_damaged_checkpoint_fails_clearly(tmp_path):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot be read"):
        checkpoint.load(bad)
    with pytest.raises(InputError, match="does not exist"):
        checkpoint.load(tmp_path / "missing.pt")


def test_farthest_codes_cover_the_extremes():
    codes = torch.tensor([[0.0], [0.1], [-0.1], [5.0], [-4.0], [0.05]])
    chosen = farthest_codes(codes, 3)
    # starts nearest the mean (0.175), then the two farthest extremes
    assert chosen.flatten().tolist() == pytest.approx([0.1, 5.0, -4.0])
