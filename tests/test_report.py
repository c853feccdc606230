"""task=report: job collection, labels, the Pareto front, and the files it writes."""

import csv
import json
import math

import pytest

from framework.core import registry
from framework.core.errors import ConfigError, InputError
from framework.inference.sweep_report import ReportOptions, collect, pareto_front, write_report
from tests.conftest import compose, run_cli


def test_pareto_front_analytic_cases():
    # (quality, cost): b dominates a; c is cheapest; d is best; e ties d's quality but costs more
    q = [20.0, 22.0, 18.0, 25.0, 25.0, math.nan]
    c = [10.0, 8.0, 1.0, 30.0, 31.0, 0.5]
    assert pareto_front(q, c) == [False, True, True, True, False, False]
    assert pareto_front([1.0, 1.0], [2.0, 2.0]) == [True, True]  # equal points: neither strictly
    assert pareto_front([], []) == []


def _job(root, name, overrides, metrics):
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    if metrics is not None:
        (job / "metrics.json").write_text(json.dumps(metrics))
    return job


@pytest.fixture
def sweep(tmp_path):
    root = tmp_path / "multirun"
    common = "train.steps=50"
    _job(root, "0_enc=fourier", ["encoder=fourier", common],
         {"psnr_val": 20.0, "psnr_novel": 18.0, "ms_per_frame": 40.0, "note": "text"})
    _job(root, "1_enc=hash", ["encoder=hash", common],
         {"psnr_val": 24.0, "psnr_novel": 17.0, "ms_per_frame": 90.0})
    _job(root, "2_enc=sh", ["encoder=oneblob", common],
         {"psnr_val": 19.0, "psnr_novel": 15.0, "ms_per_frame": 60.0})
    _job(root, "3_enc=broken", ["encoder=identity", common], None)  # failed: no metrics
    stage = root / "1_enc=hash" / "evaluate"
    stage.mkdir()
    (stage / "metrics.json").write_text(json.dumps({"psnr_val": 99.0}))  # not a job
    return root


def test_collect_labels_by_distinguishing_overrides(sweep):
    jobs, failed = collect(sweep)
    assert [j.label for j in jobs] == ["encoder=fourier", "encoder=hash", "encoder=oneblob"]
    assert [p.name for p in failed] == ["3_enc=broken"]
    assert "note" not in jobs[0].metrics  # only numbers are metrics


def test_report_files_and_front(sweep, tmp_path):
    out = tmp_path / "out"
    summary = write_report(sweep, out)
    assert summary == {"jobs": 3, "failed_jobs": 1, "pareto_psnr_val": 2, "pareto_psnr_novel": 1}
    md = (out / "report.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| `")]
    assert [r.split("`")[1] for r in rows] == ["encoder=fourier", "encoder=oneblob",
                                               "encoder=hash"]  # sorted by cost
    assert "3_enc=broken" in md and "frontier.png" in md
    with open(out / "report.csv") as f:
        table = list(csv.DictReader(f))
    front = {r["label"]: (r["pareto_psnr_val"], r["pareto_psnr_novel"]) for r in table}
    assert front == {"encoder=fourier": ("1", "1"), "encoder=hash": ("1", "0"),
                     "encoder=oneblob": ("0", "0")}
    assert (out / "frontier.png").stat().st_size > 10_000


def test_bench_jobs_get_a_side_by_side_table(tmp_path):
    root = tmp_path / "sweep"
    for k, enc in enumerate(("fourier", "hash")):
        _job(root, f"{k}", [f"encoder={enc}"], {"ms_per_frame": 5.0 + k,
                                                "bench.model.encoding.ms": 1.0 + k,
                                                "bench.model.encoding.std_ms": 0.1,
                                                "bench.model.encoding.share": 0.2})
    write_report(root, tmp_path / "out")
    table = (tmp_path / "out" / "bench_table.md").read_text().splitlines()
    assert table[0] == "| category | encoder=fourier | encoder=hash |"
    assert not (tmp_path / "out" / "frontier.png").exists()  # no quality metric: no plot


def test_a_report_run_inside_the_sweep_is_not_a_failed_job(sweep):
    own = sweep / "report-run"
    (own / ".hydra").mkdir(parents=True)
    (own / ".hydra" / "overrides.yaml").write_text("- task=report\n")
    write_report(sweep, own)
    assert "report-run" not in (own / "report.md").read_text()
    assert "3_enc=broken" in (own / "report.md").read_text()  # a real failure still shows


def test_report_errors_are_clear(tmp_path):
    with pytest.raises(InputError, match="not a directory"):
        collect(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no finished jobs"):
        collect(tmp_path / "empty")
    cfg = compose(["task=report"])
    with pytest.raises(ConfigError, match="sweep_dir"):
        registry.build("task", cfg.task).run(cfg, tmp_path)


def test_the_issue_command_line(sweep, tmp_path):
    result = run_cli("task=report", f"sweep_dir={sweep}", f"hydra.run.dir={tmp_path / 'run'}",
                     cwd=tmp_path, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "Pareto-optimal for psnr_val" in result.stdout
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert metrics["jobs"] == 3 and (tmp_path / "run" / "frontier.png").is_file()


@pytest.mark.slow
def test_retime_times_trained_jobs_side_by_side_and_keeps_their_own_timing(tmp_path):
    import shutil

    from tests.tiny_avatar import train_tiny_avatar

    checkpoint = train_tiny_avatar(tmp_path / "avatar")
    root = tmp_path / "multirun"
    for name, ms in (("0_deformer=none", 1e6), ("1_deformer=dq_grid", 2e6)):
        job = _job(root, name, [name.split("_", 1)[1]], {"psnr_val": 20.0, "ms_per_frame": ms})
        (job / "train").mkdir()
        shutil.copy(checkpoint, job / "train" / "checkpoint.pt")
        # a checkpoint names its dataset relative to itself: the same layout beside it
        shutil.copytree(checkpoint.parent.parent / "pre" / "dataset", job / "pre" / "dataset")
    _job(root, "2_untrained", ["deformer=offset"], {"psnr_val": 1.0, "ms_per_frame": 5.0})
    write_report(root, tmp_path / "report", ReportOptions(retime_rounds=2, retime_frames=1))
    rows = {r["job"]: r["metrics"] for r in
            json.loads((tmp_path / "report" / "report.json").read_text())}
    for name, own in (("0_deformer=none", 1e6), ("1_deformer=dq_grid", 2e6)):
        assert rows[name]["ms_per_frame_job"] == own  # the job's own number is kept
        assert 0 < rows[name]["ms_per_frame"] < own  # replaced by a real re-timing
    assert rows["2_untrained"]["ms_per_frame"] == 5.0 and "ms_per_frame_job" not in \
        rows["2_untrained"]  # no checkpoint: nothing to re-time
    assert "re-timed after the sweep, the 2 checkpoints" in \
        (tmp_path / "report" / "report.md").read_text()


def test_the_report_callback_takes_the_report_task_options():
    """The sweep configs' callback and task=report share one schema: same defaults, same
    checks (Hydra hands lists over as ListConfig)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    target = "framework.tasks.report.ReportCallback"
    callback = instantiate(OmegaConf.create({"_target_": target, "quality": ["psnr_val"]}))
    assert callback.opts == ReportOptions(name="report", quality=["psnr_val"])
    with pytest.raises(Exception, match="task.retime_frames=0: must be >= 1"):
        instantiate(OmegaConf.create({"_target_": target, "retime_frames": 0}))
