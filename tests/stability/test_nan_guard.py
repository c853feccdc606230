"""A huge learning rate is caught by the trainer's NaN guard, and the last checkpoint on disk
stays loadable with finite weights."""

import pytest
import torch
from omegaconf import open_dict

from framework.core import checkpoint
from framework.data.dataset import Dataset
from framework.training.trainer import Trainer, TrainingDiverged
from tests.conftest import compose
from tests.sphere_dataset import write_sphere_dataset


def test_huge_learning_rate_diverges_cleanly(tmp_path):
    dataset = Dataset.load(write_sphere_dataset(tmp_path / "sphere", size=8, frames=4))
    cfg = compose(["encoder=hash", "encoder.num_levels=2", "encoder.log2_table_size=8",
                   "encoder.max_resolution=16", "deformer=none", "sampler=uniform",
                   "sampler.num_samples=8", "train.batch_rays=32", "train.steps=40",
                   "train.lr=1e30", "train.checkpoint_every=1", "train.val_every=1000",
                   "train.log_every=1000"])
    with open_dict(cfg):
        cfg.train.dataset = str(dataset.root)
    trainer = Trainer(cfg, dataset, tmp_path, "cpu")
    with pytest.raises(TrainingDiverged, match="diverged"):
        trainer.run()
    saved = checkpoint.load(trainer.ckpt_path)
    assert all(torch.isfinite(v).all() for v in saved["model"].values()
               if v.is_floating_point())
    assert saved["step"] < 40
