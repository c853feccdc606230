"""A tiny trained avatar for the live-path and export tests (about 10 s on 2 CPU cores).

The synthetic head, 8 frames, a 24-pixel crop, the ``landmark`` pose, a small hash grid, a
small ``dq_grid`` deformer and three training steps: the weights are barely trained, which is
all the stream and export tests need (the real pipeline, tiny sizes, every piece present).
"""

from __future__ import annotations

from pathlib import Path
from typing import List

#: the synthetic clip the avatar is trained on (the stream tests stream a clip of the same head)
DATA = ["data=synthetic", "data.num_frames=8", "data.width=96", "data.height=72",
        "data.image_size=24"]
MODEL = ["encoder.num_levels=4", "encoder.log2_table_size=12", "encoder.max_resolution=64",
         "deformer.resolution=6", "deformer.width=16", "field.hidden_dim=16",
         "field.color_hidden_dim=16", "sampler.resolution=16", "sampler.num_steps=24"]


def train_tiny_avatar(root: Path, model: List[str] = ()) -> Path:
    """Preprocess + train under ``root``; returns the checkpoint path."""
    from omegaconf import open_dict

    from framework.core import registry
    from framework.data.dataset import Dataset
    from framework.training.trainer import Trainer
    from tests.conftest import compose

    cfg = compose(DATA + MODEL + list(model) + [
        "pose=landmark", "task=preprocess", "task.novel_every=0", "train.steps=3",
        "train.batch_rays=256", "train.val_every=1000", "train.checkpoint_every=1000",
        "train.log_every=1000"])
    registry.build("task", cfg.task).run(cfg, root / "pre")
    with open_dict(cfg):
        cfg.train.dataset = str(root / "pre" / "dataset")
    trainer = Trainer(cfg, Dataset.load(cfg.train.dataset), root / "train", "cpu")
    trainer.run()
    return trainer.ckpt_path


def bake_tiny(checkpoint: Path, output: Path, steps: int = 4, batch_rays: int = 128, seats=(),
              **bake) -> object:
    """``bake_checkpoint`` of a tiny avatar with ``bake.*`` values ``bake`` (resolution 24
    unless given), ``steps`` distillation steps of ``batch_rays`` rays, the default
    ``inference.*``; returns the BakeReport."""
    from dataclasses import replace

    from framework.core.config import BakeConfig, InferenceConfig
    from framework.training.bake import bake_checkpoint

    opts = BakeConfig(**{"resolution": 24, **bake})
    opts.distil = replace(opts.distil, steps=steps, batch_rays=batch_rays)
    return bake_checkpoint(checkpoint, output, opts, InferenceConfig(), seats)
