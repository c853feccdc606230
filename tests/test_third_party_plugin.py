"""The example third-party package is discovered after a real (non-editable) pip install."""

import os
import subprocess
import sys

import pytest

from tests.conftest import REPO, run_cli

EXAMPLE = REPO / "examples" / "roundtable-gaussian-fourier"


@pytest.fixture(scope="module")
def installed_example(tmp_path_factory):
    """pip-install the example into its own target dir and expose it through PYTHONPATH."""
    target = tmp_path_factory.mktemp("site")
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation",
         "--no-index", "--quiet", "--target", str(target), str(EXAMPLE)],
        capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    assert not (target / "roundtable_gaussian_fourier" / "__init__.py").is_symlink()
    return {"PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")])}


def test_help_lists_the_plugin_option(installed_example, tmp_path):
    out = run_cli("--help", cwd=tmp_path, env_extra=installed_example)
    assert out.returncode == 0, out.stderr
    encoders = next(l for l in out.stdout.splitlines() if l.startswith("encoder: "))
    assert "gaussian_fourier" in encoders


def test_plugin_runs_by_name_with_its_schema(installed_example, tmp_path):
    out = run_cli("encoder=gaussian_fourier", "encoder.sigma=4", "task=inspect",
                  "hydra.run.dir=run", cwd=tmp_path, env_extra=installed_example)
    assert out.returncode == 0, out.stderr
    assert "configured encoder: gaussian_fourier" in out.stdout
    assert "roundtable-gaussian-fourier" in (tmp_path / "run" / "versions.json").read_text()
    bad = run_cli("encoder=gaussian_fourier", "encoder.sigma=-1", "task=inspect",
                  cwd=tmp_path, env_extra=installed_example)
    assert bad.returncode != 0 and "encoder.sigma must be > 0" in bad.stderr


def test_plugin_encoder_computes_features(installed_example):
    code = ("import torch; from framework.core.discovery import load_plugins; "
            "from framework.core.registry import build; load_plugins(); "
            "e = build('encoder', {'name': 'gaussian_fourier', 'num_features': 8}, in_dim=3); "
            "y = e(torch.rand(5, 3)); assert y.shape == (5, 19), y.shape; "
            "assert torch.allclose(y[:, 3:11] ** 2 + y[:, 11:] ** 2, torch.ones(5, 8)); print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, **installed_example}, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_a_broken_plugin_is_reported_and_skipped(tmp_path):
    """An entry point that raises must not stop the framework or the other plugins."""
    dist = tmp_path / "broken_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[roundtable.plugins]\nbroken = broken_mod:hook\n")
    (tmp_path / "broken_mod.py").write_text("def hook():\n    raise ImportError('needs libfoo')\n")
    out = run_cli("task=inspect", "hydra.run.dir=run", cwd=tmp_path,
                  env_extra={"PYTHONPATH": str(tmp_path)})
    assert out.returncode == 0, out.stderr
    assert "plugin 'broken'" in out.stderr and "needs libfoo" in out.stderr
