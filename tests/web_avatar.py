"""The tiny baked avatar of the browser-path tests (tests/test_web_*.py), made once a session:
the tiny trained avatar (tests/tiny_avatar.py) baked on a 24^3 grid with a few distillation
steps, about 25 s on 2 CPU cores."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def web_baked(tmp_path_factory):
    """The baked checkpoint's path."""
    from framework.core.config import BakeConfig
    from framework.training.bake import bake_checkpoint
    from tests.tiny_avatar import train_tiny_avatar

    root = tmp_path_factory.mktemp("web")
    bake_checkpoint(train_tiny_avatar(root), root / "baked.pt",
                    BakeConfig(resolution=24, steps=4, batch_rays=128))
    return root / "baked.pt"
