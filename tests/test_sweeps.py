"""The sweep configs of conf/experiment compose, name registered options, and run (Optuna)."""

import json
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from framework.core import registry
from framework.core.discovery import load_plugins
from tests.conftest import REPO, run_cli
from tests.sphere_dataset import write_sphere_dataset

VARIANTS = sorted(p.stem for p in (REPO / "conf" / "tradeoff").glob("*.yaml"))


def compose_with_hydra(overrides):
    from hydra import compose, initialize_config_module

    load_plugins()
    with initialize_config_module("conf", version_base="1.3"):
        return compose("config", overrides=list(overrides), return_hydra_config=True)


def _choices(text: str):
    """``a,b`` or ``choice(a, b)`` -> [a, b]."""
    text = text.strip()
    if text.startswith("choice("):
        text = text[len("choice("):-1]
    return [v.strip() for v in text.split(",")]


def test_tradeoff_sweeps_every_variant_and_reports():
    cfg = compose_with_hydra(["+experiment=tradeoff"])
    assert dict(cfg.hydra.sweeper.params) == {"+tradeoff": "glob(*)"}
    assert cfg.hydra.callbacks.report._target_ == "framework.tasks.report.ReportCallback"
    assert cfg.task.name == "main" and len(VARIANTS) == 14


@pytest.mark.parametrize("variant", VARIANTS)
def test_each_tradeoff_variant_composes_to_what_it_says(variant):
    cfg = compose_with_hydra(["+experiment=tradeoff", f"+tradeoff={variant}"])
    text = (REPO / "conf" / "tradeoff" / f"{variant}.yaml").read_text()
    own = OmegaConf.create(text)
    for line in text.splitlines():  # "  - override /encoder: hash"
        if "override /" in line:
            group, name = line.split("override /")[1].split(":")
            assert cfg[group].name == name.strip()
    for key, value in OmegaConf.to_container(own).items():
        if key != "defaults":
            for sub, v in value.items():
                assert cfg[key][sub] == v, f"{variant}: {key}.{sub}"


def test_grid_and_optuna_name_registered_options():
    for experiment in ("tradeoff_grid", "optuna"):
        params = compose_with_hydra([f"+experiment={experiment}"]).hydra.sweeper.params
        assert {"encoder", "deformer", "sampler", "data.image_size"} <= set(params)
        for kind in ("encoder", "deformer", "sampler"):
            assert set(_choices(params[kind])) <= set(registry.names(kind)), experiment


def test_optuna_is_multi_objective_on_joblib():
    cfg = compose_with_hydra(["+experiment=optuna"])
    sweeper = cfg.hydra.sweeper
    assert sweeper._target_.endswith("OptunaSweeper") and "NSGAII" in sweeper.sampler._target_
    assert list(sweeper.direction) == ["maximize", "minimize"]
    assert list(cfg.objectives) == ["psnr_val", "ms_per_frame"]
    assert "joblib" in cfg.hydra.launcher._target_.lower()


@pytest.mark.slow
def test_two_optuna_trials_of_bench_end_to_end(tmp_path):
    dataset = write_sphere_dataset(tmp_path / "sphere", size=12, frames=4)
    sweep = tmp_path / "sweep"
    result = run_cli("-m", "+experiment=optuna", "task=bench", "hydra.sweeper.n_trials=2",
                     f"bench.dataset={dataset}", "bench.frames=1", "bench.warmup=0",
                     "bench.overhead_rounds=0", f"hydra.sweep.dir={sweep}", cwd=tmp_path,
                     env_extra={"OMP_NUM_THREADS": "1"}, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    results = OmegaConf.load(sweep / "optimization_results.yaml")
    assert 1 <= len(results.solutions) <= 2
    for solution in results.solutions:
        assert len(solution["values"]) == 2  # (psnr_val, ms_per_frame)
    jobs = [json.loads(p.read_text()) for p in Path(sweep).rglob("metrics.json")]
    assert len(jobs) == 2 and all({"psnr_val", "ms_per_frame"} <= set(m) for m in jobs)
    assert (sweep / "report" / "report.md").is_file()
