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


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    """The analytic sphere dataset (tests/sphere_dataset.py), 10 frames of 24 pixels."""
    from framework.data.dataset import Dataset
    from tests.sphere_dataset import write_sphere_dataset

    return Dataset.load(write_sphere_dataset(tmp_path_factory.mktemp("data") / "sphere",
                                            size=24, frames=10))


@pytest.fixture(scope="module")
def saved(sphere, tmp_path_factory) -> Path:
    """An untrained checkpoint of the tiny model on ``sphere`` (no training step: its format
    and weights are what the tests need, not their quality)."""
    from framework.training.trainer import Trainer
    from tests.sphere_dataset import make_cfg

    out = tmp_path_factory.mktemp("saved")
    trainer = Trainer(make_cfg(sphere, out), sphere, out, "cpu")
    trainer.save()
    return trainer.ckpt_path


def run_main(capsys, *args: str):
    """``python -m framework.run ARGS`` in this process (no interpreter start-up): returns
    ``(exit code, stdout, stderr)``; a traceback shows in stderr as it would on the terminal."""
    from unittest import mock

    from framework.run import main

    capsys.readouterr()
    code = 0
    with mock.patch.object(sys, "argv", ["framework.run", *args]):
        try:
            main()
        except SystemExit as stop:
            code = stop.code if isinstance(stop.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


_DIE_MID_WRITE = """
import importlib, os, signal, sys
from pathlib import Path

module, name, arg, after = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
owner = importlib.import_module(module)
real, calls = getattr(owner, name), []

def dying(*args, **kwargs):
    calls.append(None)
    result = real(*args, **kwargs)
    if len(calls) > after:  # leave this write half done, as a kill in its middle would
        path = Path(args[arg])
        path.write_bytes(path.read_bytes()[:path.stat().st_size // 2])
        os.kill(os.getpid(), signal.SIGKILL)
    return result

setattr(owner, name, dying)
exec(sys.argv[5])
"""


def run_killed(code: str, writer: str, path_arg: int, after: int = 0) -> None:
    """Run ``code`` in a fresh interpreter that is SIGKILLed in the middle of a write: the
    ``after + 1``-th call of ``writer`` (``module:function``, whose argument ``path_arg`` is the
    file it writes) leaves that file half written, then the process kills itself."""
    module, name = writer.split(":")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    done = subprocess.run([sys.executable, "-c", _DIE_MID_WRITE, module, name, str(path_arg),
                           str(after), code], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == -9, f"not killed mid-write (exit {done.returncode}):\n" \
        f"{done.stderr[-2000:]}"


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
