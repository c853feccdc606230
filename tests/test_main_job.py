"""The default job end to end through the CLI, on a tiny synthetic head; bad inputs fail clearly."""

import json

import pytest

from tests.conftest import run_cli

TINY = ["preset=fast", "data.num_frames=10", "data.image_size=32", "train.steps=20",
        "train.max_seconds=0", "train.batch_rays=256", "encoder.num_levels=4",
        "encoder.log2_table_size=12", "encoder.max_resolution=64", "sampler.resolution=32",
        "sampler.num_steps=64", "deformer.resolution=6", "train.occupancy_codes=2",
        "field.hidden_dim=32", "render.size=32", "render.turntable_frames=4",
        "render.seats=3", "evaluate.max_frames=1", "evaluate.max_novel_views=2"]


@pytest.mark.slow
def test_main_job_writes_avatar_metrics_and_round_table_views(tmp_path):
    out = run_cli(*TINY, "hydra.run.dir=run", cwd=tmp_path, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    run = tmp_path / "run"
    metrics = json.loads((run / "metrics.json").read_text())
    for key in ("psnr_val", "ssim_val", "psnr_masked_val", "ssim_masked_val", "psnr_novel",
                "psnr_masked_novel", "ms_per_frame", "samples_per_ray", "train_seconds",
                "parameters", "peak_memory_mb"):
        assert key in metrics and metrics[key] == metrics[key], key  # present, not NaN
    assert metrics["psnr_masked_val"] < metrics["psnr_val"]  # the background is the easy part
    assert metrics["train_steps"] == 20 and metrics["views_novel"] == 2
    assert metrics["frames_val"] == 1 and metrics["frames_val_excluded"] == 0
    for path in ("preprocess/dataset/dataset.json", "train/checkpoint.pt",
                 "evaluate/eval_val.png", "evaluate/eval_novel.png", "render/seats.png",
                 "render/seat_2.png", "render/turntable.mp4"):
        assert (run / path).is_file(), path
    assert "held-out frames:  PSNR" in out.stdout


@pytest.mark.parametrize("args, message", [
    (["task=train", "train.dataset=/nonexistent/ds"], "/nonexistent/ds is not a dataset"),
    (["task=train"], "no dataset given"),
    (["task=evaluate", "avatar=/nonexistent/c.pt"], "checkpoint /nonexistent/c.pt does not exist"),
    (["task=render"], "task=render needs avatar"),
])
def test_bad_inputs_fail_with_one_clear_line(tmp_path, args, message):
    out = run_cli(*args, cwd=tmp_path)
    assert out.returncode == 2
    assert message in out.stderr and "Traceback" not in out.stderr
