"""Bad input is one ``roundtable: error:`` line (exit 2) before any work (issue 16).

Each case runs ``python -m framework.run`` in this process (``run_main``): the same path as the
command line, without an interpreter start-up per case.
"""

import json
import os
import re
import shutil

import pytest
import torch

from tests.conftest import run_main
from tests.sphere_dataset import TINY_MODEL, make_cfg


def _other_expression_size(dataset, root):
    """A copy of ``dataset`` whose expression codes have one value fewer."""
    shutil.copytree(dataset.root, root)
    meta = json.loads((root / "dataset.json").read_text())
    meta["expression_dim"] -= 1
    for frame in meta["frames"]:
        frame["expression"] = frame["expression"][:-1]
    for key in ("mean", "std"):
        meta["expression_normalisation"][key] = meta["expression_normalisation"][key][:-1]
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


@pytest.fixture
def places(tmp_path, sphere, saved):
    """What the cases' arguments name: ``{run}`` the run folder, ``{file}`` a plain file, ..."""
    (tmp_path / "file").write_text("not a folder")
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    shutil.copy(saved, occupied / "checkpoint.pt")
    readonly = tmp_path / "readonly"
    readonly.mkdir()
    readonly.chmod(0o555)
    (tmp_path / "conf" / "preset").mkdir(parents=True)  # task=analyze's preset, badly edited
    (tmp_path / "conf" / "preset" / "recommended.yaml").write_text("train:\n  lr: [1, 2\n")
    tiny_std = shutil.copytree(sphere.root, tmp_path / "tiny_std")
    meta = json.loads((tiny_std / "dataset.json").read_text())
    meta["expression_normalisation"]["std"][0] = 1e-300  # 0 in float32
    (tiny_std / "dataset.json").write_text(json.dumps(meta))
    yield {"run": tmp_path / "run", "file": tmp_path / "file", "dataset": sphere.root,
           "conf": tmp_path / "conf", "tiny_std": tiny_std,
           "ckpt": saved, "occupied": occupied, "readonly": readonly,
           "other": _other_expression_size(sphere, tmp_path / "other")}
    readonly.chmod(0o755)


TRAIN = ["task=train", "train.dataset={dataset}", "train.steps=1", *TINY_MODEL]
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
AS_ROOT = pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")


@pytest.mark.parametrize("args, message", [
    (["task=inspect", "+train.foo=1"], r"unknown key 'train.foo' in TrainConfig; valid keys: "
     "dataset, checkpoint, resume, overwrite,"),
    (["task=inspect", "++encoder.foo=1"], "unknown key 'encoder.foo' in HashEncoder.Config"),
    ([*TRAIN, "device=foo"], "device=foo is not a device; use auto, cpu, cuda"),
    pytest.param([*TRAIN, "device=cuda"], "device=cuda: this machine has no CUDA device",
                 marks=NO_CUDA),
    (["task=inspect", "hydra.run.dir={file}/run"],
     "hydra.run.dir: .*/file/run cannot be created: .*/file is a file, not a folder"),
    (["task=inspect", "hydra.run.dir=/proc/roundtable-run"],
     "hydra.run.dir: /proc/roundtable-run cannot be written"),
    pytest.param(["task=inspect", "hydra.run.dir={readonly}/run"],
                 "hydra.run.dir: .*readonly/run cannot be written", marks=AS_ROOT),
    ([*TRAIN, "train.checkpoint={file}/c.pt"], "train.checkpoint: .* is a file, not a folder"),
    (["task=preprocess", "data.dataset_dir={file}/ds"], "data.dataset_dir: .* is a file"),
    (["task=bake", "avatar={ckpt}", "bake.output={file}/b.pt"],
     "bake.output: .* is a file"),
    (["task=export", "avatar={ckpt}", "export.output={file}/onnx"],
     "export.output: .* is a file"),
    ([*TRAIN, "train.batch_rays=1000000000000"], r"train.batch_rays=1000000000000 needs at "
     r"least .* GiB of memory \(256 bytes per ray before its samples\); cpu has .* available"),
    (["task=render", "avatar={ckpt}", "render.size=100000"],
     r"render.size=100000 needs at least .* GiB of memory \(64 bytes per pixel"),
    ([*TRAIN, "train.checkpoint={occupied}/checkpoint.pt"], "occupied/checkpoint.pt already "
     "holds a checkpoint: continue it with train.resume=true, replace it with "
     "train.overwrite=true"),
    # issue 32: Hydra's two lines and a link
    (["task=inspect", "train.lr=[1,"], r"override 'train.lr=\[1,' cannot be parsed: no "
     r"viable alternative at input '\[1,'$"),
])
def test_bad_input_is_one_line_before_any_work(capsys, places, args, message):
    run = places["run"]
    code, _, err = run_main(capsys, f"hydra.run.dir={run}",
                            *(a.format(**places) for a in args))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("roundtable: error: ") and re.search(message, lines[0]), lines[0]
    assert not (run / "resolved_config.yaml").exists()  # refused before the job started


@pytest.mark.parametrize("args, message", [
    ([*TRAIN, "train.background=[1e30,0,0]"],  # was blamed on the learning rate
     r"train.background=\[1e\+30, 0.0, 0.0\]: must be an RGB colour: 3 values in \[0, 1\]$"),
    (["task=train", "train.dataset={tiny_std}", "train.steps=1", *TINY_MODEL],  # was "deformer
     # expression code (one row per point) contains NaN or inf"
     r"tiny_std/dataset.json.*expression_normalisation.std must be at least 1e-06 \(the floor "
     r"task=preprocess writes\), has 1e-300$"),
])
def test_inputs_out_of_range_are_named_before_step_one(capsys, places, args, message):
    """Issue 32: inputs that train into NaN are refused, naming the key, before any step."""
    run = places["run"]
    code, _, err = run_main(capsys, f"hydra.run.dir={run}", *(a.format(**places) for a in args))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and re.search(message, lines[0]), err
    assert not (run / "checkpoint.pt").exists()


def test_a_yaml_syntax_error_in_a_config_dir_is_one_line(capsys, places):
    """Issue 32: task=analyze's preset, edited into invalid YAML and run as it says
    (``--config-dir <run> preset=recommended``), was the YAML parser's traceback."""
    code, _, err = run_main(capsys, "--config-dir", str(places["conf"]), "preset=recommended",
                            f"hydra.run.dir={places['run']}")
    assert code == 2 and err.strip().splitlines() == [
        f"roundtable: error: {places['conf']}/preset/recommended.yaml, line 3, column 1: not "
        "valid YAML (expected ',' or ']', but got '<stream end>')"], err


def test_evaluating_on_a_dataset_of_another_expression_size_is_one_line(capsys, places):
    code, _, err = run_main(capsys, f"hydra.run.dir={places['run']}", "task=evaluate",
                            f"avatar={places['ckpt']}",
                            f"evaluate.dataset={places['other']}")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert re.search(r"checkpoint .* takes 3-value expression codes; dataset .*other has "
                     "2-value ones", err)
    assert not (places["run"] / "metrics.json").exists()


@pytest.mark.parametrize("option", ["train.resume=true", "train.overwrite=true"])
def test_an_occupied_checkpoint_is_taken_when_asked_for(places, sphere, option):
    from framework.training.trainer import check_training

    check_training(make_cfg(sphere, places["occupied"], option), places["run"])
