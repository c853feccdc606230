"""The tiny Gaussian head of the browser-path tests (tests/test_web_splats.py), made once a
session: ``field=gaussians`` trained 4 steps on the analytic sphere (bound splats on the
Delaunay mesh of its 40 landmarks, whose first expression moves 10 of them; free splats from
its hull), and the two avatars the tests render from it."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def splat_checkpoint(tmp_path_factory):
    """The trained checkpoint's path."""
    from framework.data.dataset import Dataset
    from framework.training.trainer import Trainer
    from tests.sphere_dataset import write_sphere_dataset
    from tests.test_gaussian_field import splat_cfg

    root = tmp_path_factory.mktemp("splats")
    data = Dataset.load(write_sphere_dataset(root / "sphere", size=24, frames=10))
    cfg = splat_cfg(data, root, "train.steps=4", "deformer=dq_grid")
    trainer = Trainer(cfg, data, root, "cpu")
    trainer.run()
    return trainer.ckpt_path


def splat_variants(path):
    """``rigid`` (free splats stay) and ``deformed`` (dq_grid moves them by millimetres to
    centimetres): tests/web_avatar.py's :func:`rigid_and_deformed` of the trained head."""
    from framework.rendering.avatar import load_avatar
    from tests.web_avatar import rigid_and_deformed

    return rigid_and_deformed(load_avatar(path))
