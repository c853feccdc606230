"""Shared test helpers: composing the real configs, locating ../shared/data."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import List

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def pytest_configure(config):
    # one thread per xdist worker: two workers on two cores must not oversubscribe them
    torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def compose(overrides: List[str] = ()):
    """Compose ``conf/config.yaml`` with overrides, after loading every plugin."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    from framework.core.discovery import load_plugins

    load_plugins()
    with initialize_config_module("conf", version_base="1.3"):
        return hydra_compose("config", overrides=list(overrides))


def run_cli(*args: str, cwd: Path, env_extra: dict | None = None, timeout: float = 300):
    """Run ``python -m framework.run`` in a subprocess; returns the CompletedProcess."""
    env = dict(os.environ)
    env.update(env_extra or {})
    return subprocess.run([sys.executable, "-m", "framework.run", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def shared_file(name: str) -> Path:
    """A file of ../shared/data, or skip the test saying why it is absent."""
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"{path} not found: the shared test data lives beside the checkout "
                    "(../shared/data); tests on real clips skip without it")
    return path


@pytest.fixture(scope="session")
def tiny_avatar(tmp_path_factory) -> Path:
    """The checkpoint of ``tests/tiny_avatar.py`` (trained once per test process)."""
    from tests.tiny_avatar import train_tiny_avatar

    return train_tiny_avatar(tmp_path_factory.mktemp("tiny_avatar"))


@pytest.fixture
def artefacts(tmp_path) -> Path:
    """Where a test keeps what a person would look at (screenshots): ``ROUNDTABLE_ARTEFACTS``
    when set, else the test's own temporary directory."""
    root = Path(os.environ.get("ROUNDTABLE_ARTEFACTS") or tmp_path)
    root.mkdir(parents=True, exist_ok=True)
    return root
