"""``python -m framework.run``: help, composed config, clear config errors, multirun."""

import json

import pytest
from omegaconf import OmegaConf

from tests.conftest import run_cli


def test_help_lists_every_group_with_its_options(tmp_path):
    from framework.core import registry
    from framework.core.discovery import load_plugins

    load_plugins()
    out = run_cli("--help", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    for kind in ("encoder", "task"):
        line = next(l for l in out.stdout.splitlines() if l.startswith(f"{kind}: "))
        assert set(line.split(": ", 1)[1].split(", ")) >= set(registry.names(kind)) - {"zz"}


def test_cfg_job_prints_the_resolved_config(tmp_path):
    out = run_cli("--cfg", "job", "encoder=identity", "encoder.scale=2.5", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert "scale: 2.5" in out.stdout and "name: identity" in out.stdout


@pytest.mark.parametrize("override, message", [
    ("encoder=hsh", "encoder 'hsh' is not registered; choices: "),
    ("encoder.scal=3", "unknown key 'encoder.scal' in IdentityEncoder.Config; valid keys: name, scale"),
    ("encoder.scale=abc", "encoder.scale: Value 'abc' of type 'str' could not be converted to Float"),
    ("trian.steps=3", "unknown key 'trian' in RoundtableConfig; valid keys: seed,"),
    ("encoder.scale=nan", "encoder.scale is nan; it must be a finite number"),
    ("seed=???", "missing required value(s): seed"),
    ("render.checkpoint=a.pt", "unknown key 'render.checkpoint' in RenderConfig; valid keys: "),
    ("render.checkpoint=a.pt", "the one top-level key avatar=<file>"),
])
def test_config_errors_are_one_clear_line(tmp_path, override, message):
    out = run_cli("encoder=identity", override, cwd=tmp_path)
    assert out.returncode != 0
    assert message in out.stderr
    assert "Traceback" not in out.stderr + out.stdout


def test_run_dir_holds_resolved_config_versions_and_metrics(tmp_path):
    out = run_cli("task=inspect", "hydra.run.dir=run", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    run = tmp_path / "run"
    assert "name: inspect" in (run / "resolved_config.yaml").read_text()
    assert "roundtable" in json.loads((run / "versions.json").read_text())
    assert json.loads((run / "metrics.json").read_text())["registered_encoders"] >= 1
    # saved configs name components by registry name, never by import path
    assert "_target_" not in (run / "resolved_config.yaml").read_text()


def test_multirun_writes_one_directory_per_job(tmp_path):
    out = run_cli("-m", "encoder=fourier,oneblob,hash", "task=inspect",
                  "hydra.sweep.dir=sweep", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    jobs = sorted(p for p in (tmp_path / "sweep").iterdir() if p.is_dir())
    assert len(jobs) == 3
    for job in jobs:
        assert json.loads((job / "metrics.json").read_text())
    names = {OmegaConf.load(job / "resolved_config.yaml").encoder.name for job in jobs}
    assert names == {"fourier", "oneblob", "hash"}
