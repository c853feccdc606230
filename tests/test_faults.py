"""Faults (issue 16): writes that survive a kill or a power cut, and random damage to the
files users hand us, which ends in success or one ``roundtable: error:`` line, never a traceback.
"""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from framework.core import io
from framework.core.errors import InputError
from framework.data.dataset import Dataset
from tests.conftest import run_killed, run_main
from tests.hostile_json import PROPERTY, mutate
from tests.sphere_dataset import TINY_MODEL, write_sphere_dataset


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_atomic_writes_reach_the_disk_before_and_after_the_rename(tmp_path, monkeypatch):
    """The file's data is flushed before it takes the name, the folder's entry after."""
    events = []
    fsync, replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(
        ("fsync", os.readlink(f"/proc/self/fd/{fd}"))), fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda a, b: (events.append(("replace", str(b))),
                                                     replace(a, b))[1])
    target = tmp_path / "out.json"
    io.write_json(target, {"a": 1})
    (kind0, tmp), *rest = events
    assert kind0 == "fsync" and os.path.basename(tmp).startswith(".out.json.")
    assert rest == [("replace", str(target)), ("fsync", str(tmp_path))]


def test_the_next_writer_removes_temporaries_of_killed_writers(tmp_path):
    dead, alive = _dead_pid(), os.getppid()
    target = tmp_path / "metrics.json"
    orphan = tmp_path / f".metrics.json.{dead}-x1y2.tmp.json"
    busy = tmp_path / f".metrics.json.{alive}-x1y2.tmp.json"  # a writer still at work
    other = tmp_path / f".other.json.{dead}-x1y2.tmp.json"  # another file's
    for path in (orphan, busy, other):
        path.write_text("half")
    orphan_dir = tmp_path / f".metrics.json.{dead}-abcd.tmp"
    orphan_dir.mkdir()
    io.write_json(target, {"a": 1})
    assert json.loads(target.read_text()) == {"a": 1}
    assert not orphan.exists() and not orphan_dir.exists()
    assert busy.exists() and other.exists()


def _temporaries(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


def test_a_dataset_write_killed_midway_keeps_the_previous_dataset(tmp_path):
    path = tmp_path / "sphere"
    write_sphere_dataset(path, size=16, frames=8, arc_degrees=60)
    before = Dataset.load(path).cameras()
    run_killed(f"from tests.sphere_dataset import write_sphere_dataset\n"
               f"write_sphere_dataset({str(path)!r}, size=16, frames=8)",
               "framework.data.dataset:_write_png", path_arg=0, after=4)
    assert _temporaries(tmp_path)  # the killed writer's half dataset
    np.testing.assert_array_equal(Dataset.load(path).cameras(), before)
    write_sphere_dataset(path, size=16, frames=8)
    assert not np.allclose(Dataset.load(path).cameras(), before)
    assert _temporaries(tmp_path) == []


# ------------------------------------------------- random damage: success or one clear line



def _assert_success_or_one_error_line(code: int, err: str) -> None:
    assert "Traceback" not in err and "Error executing job" not in err, err[-3000:]
    errors = [line for line in err.splitlines() if line.startswith("roundtable: error: ")]
    assert code == 0 and not errors or code == 2 and len(errors) == 1, (code, err[-3000:])


@PROPERTY
@given(data=st.data())
def test_a_damaged_dataset_json_trains_or_fails_with_one_line(capsys, tmp_path, sphere, data):
    import tempfile

    work = tempfile.mkdtemp(dir=tmp_path)
    dataset = Path(shutil.copytree(sphere.root, f"{work}/dataset"))
    meta = json.loads((dataset / "dataset.json").read_text())
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        mutate(data, meta if data.draw(st.integers(0, 3)) == 3 else meta["frames"])
    (dataset / "dataset.json").write_text(json.dumps(meta))
    code, _, err = run_main(capsys, f"hydra.run.dir={work}/run", "task=train",
                            f"train.dataset={dataset}", "train.steps=1", *TINY_MODEL)
    _assert_success_or_one_error_line(code, err)


@PROPERTY
@given(damage=st.one_of(
    st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1,
             max_size=4),
    st.floats(0, 1, exclude_max=True)))
def test_a_damaged_checkpoint_evaluates_or_fails_with_one_line(capsys, tmp_path, saved, damage):
    """Bytes overwritten anywhere (or the file cut short) end in one line, or in a result from
    the very weights that were saved (damage only where it changes nothing), never in a result
    from damaged weights."""
    import tempfile

    work = tempfile.mkdtemp(dir=tmp_path)
    data = bytearray(saved.read_bytes())
    if isinstance(damage, float):
        data = data[:int(damage * len(data))]
    else:
        for where, byte in damage:
            data[int(where * len(data))] = byte
    path = f"{work}/checkpoint.pt"
    with open(path, "wb") as f:
        f.write(bytes(data))
    code, _, err = run_main(capsys, f"hydra.run.dir={work}/run", "task=evaluate",
                            f"avatar={path}", "evaluate.max_frames=1",
                            "evaluate.max_novel_views=1")
    _assert_success_or_one_error_line(code, err)
    if code == 0:
        loaded, original = (torch.load(p, weights_only=True)["model"] for p in (path, saved))
        assert loaded.keys() == original.keys()
        assert all(torch.equal(loaded[k], original[k]) for k in original)


# --------------------------------------- issue 21: sizes checked before anything is read

#: a change of :func:`_resaved` that removes the key
DROP = object()


def _resaved(saved, path, **changes):
    """``saved``'s payload with ``changes`` (a key -> value, a function of the payload, or
    ``DROP``), written with a recomputed, valid digest: damage only a field check can find."""
    from framework.core import checkpoint

    payload = torch.load(saved, weights_only=True)
    for key, change in changes.items():
        if change is DROP:
            del payload[key]
        else:
            payload[key] = change(payload) if callable(change) else change
    checkpoint.save(path, {k: v for k, v in payload.items()
                           if k not in ("format", "version", "digest")})
    return path


def test_a_checkpoint_inflating_beyond_its_file_is_refused_before_it_is_read(tmp_path,
                                                                              monkeypatch):
    """Issue 21.2: records that declare more bytes than the file holds (a deflated tensor of
    zeros: a memory bomb) are refused from the zip's central directory, before torch.load."""
    import zipfile

    from framework.core import checkpoint

    plain, bomb = tmp_path / "plain.pt", tmp_path / "bomb.pt"
    checkpoint.save(plain, {"model": {"w": torch.zeros(2 ** 22)}})
    with zipfile.ZipFile(plain) as src, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    assert bomb.stat().st_size < 2 ** 20  # 16 MiB of records in a file of well under 1 MiB
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("torch.load was called"))
    with pytest.raises(InputError, match=r"bomb.pt is damaged: its records declare 0.0156 GiB "
                                         r"in a .* GiB file"):
        checkpoint.load(bomb)


def test_a_checkpoint_larger_than_memory_is_refused_before_it_is_read(saved, monkeypatch):
    from framework.core import checkpoint

    monkeypatch.setattr(checkpoint, "available_memory_bytes", lambda: 1000, raising=False)
    monkeypatch.setattr(torch, "load", lambda *a, **k: pytest.fail("torch.load was called"))
    with pytest.raises(InputError, match=r"checkpoint .* needs .* GiB of memory to load and "
                                         r"verify; 9.31e-07 GiB is available"):
        checkpoint.load(saved)


def test_a_tensor_claiming_more_than_its_storage_is_refused(tmp_path):
    """Issue 21.2: a stride-0 view of one element declaring 2^20 of them (the digest would
    materialise it: 2^40 would be 4 TiB) is refused before the digest is computed."""
    from framework.core import checkpoint

    checkpoint.save(tmp_path / "view.pt", {"model": {"w": torch.zeros(1).expand(2 ** 20)}})
    with pytest.raises(InputError, match=r"payload\['model'\]\['w'\] claims \[1048576\] "
                                         r"elements over a storage of 4 bytes"):
        checkpoint.load(tmp_path / "view.pt")


def test_a_model_memory_cannot_hold_is_refused_before_training(capsys, tmp_path, sphere,
                                                                monkeypatch):
    """Issue 21.2: the model's weights, gradients and Adam moments are sized (on the meta
    device) against the memory available at start-up, like train.batch_rays."""
    from framework.core import memory

    monkeypatch.setattr(memory, "available_memory_bytes", lambda device="cpu": 400_000)
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={sphere.root}", "train.steps=1", *TINY_MODEL)
    assert code == 2 and err.strip().splitlines() == [
        line for line in err.strip().splitlines() if line.startswith("roundtable: error: ")]
    assert "the model (its encoder/deformer/field/sampler settings) needs at least" in err
    assert "the largest, field.pos_encoder.embeddings, is [" in err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_the_process_memory_limit_is_the_limit(capsys, tmp_path, sphere, monkeypatch):
    """Issue 32: under ``ulimit -v`` the start-up check read the machine's free memory only,
    so a model the limit cannot hold started training and died in Adam's allocator. The
    limit (RLIMIT_AS less the address space in use) is what is available."""
    import resource

    from framework.core import memory

    status = Path("/proc/self/status").read_text()
    in_use = int(re.search(r"VmSize:\s+(\d+) kB", status).group(1)) * 1024
    real = resource.getrlimit
    monkeypatch.setattr(resource, "getrlimit", lambda which: (in_use + 2 ** 28, -1)
                        if which == resource.RLIMIT_AS else real(which))
    assert memory.available_memory_bytes() <= 2 ** 28 + 2 ** 26  # what this process has left
    model = [o for o in TINY_MODEL if not o.startswith(("encoder.log2", "encoder.max_res"))]
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={sphere.root}", "train.steps=1", *model,
                            "encoder.log2_table_size=24", "encoder.max_resolution=2048")
    assert code == 2 and len(err.strip().splitlines()) == 1, err[-2000:]
    assert "the model (its encoder/deformer/field/sampler settings) needs at least" in err


def test_the_first_steps_memory_is_checked_again_once_the_model_is_built(capsys, tmp_path,
                                                                         sphere, monkeypatch):
    """Issue 32: what the process takes after the start-up check (the dataset, libraries) is
    not there for Adam: the trainer checks its first step's share (gradients, moments, the
    update's temporaries) against what is left, before step one."""
    from framework.core import memory
    from framework.training import trainer

    monkeypatch.setattr(trainer, "check_model_size", lambda cfg, path: None)
    monkeypatch.setattr(memory, "available_memory_bytes", lambda device="cpu": 300_000)
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={sphere.root}", "train.steps=1", *TINY_MODEL)
    assert code == 2 and len(err.strip().splitlines()) == 1, err[-2000:]
    assert "(its gradients, Adam's two moments and its update's temporaries, made by the " \
           "first step); cpu has 0.000279 GiB available" in err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_a_checkpoint_config_asking_for_a_huge_table_is_refused_unallocated(saved, tmp_path,
                                                                            monkeypatch):
    """Issue 21.2: a valid digest over a config asking for a 2^30-row hash table at resolution
    2048: its state is checked against the planned (meta) graph, before the graph is built."""
    from framework.rendering import avatar

    def huge(payload):
        cfg = payload["model_config"]
        return {**cfg, "encoder": {**cfg["encoder"], "log2_table_size": 30,
                                   "max_resolution": 2048}}

    path = _resaved(saved, tmp_path / "huge.pt", model_config=huge)
    monkeypatch.setattr(avatar, "AvatarGraph", lambda *a: pytest.fail("the graph was built"))
    with pytest.raises(InputError, match=r"huge.pt: model does not fit its model config: size "
                                         r"mismatch for field.pos_encoder.embeddings: copying a "
                                         r"param with shape torch.Size\(\[\d+, 2\]\) from "
                                         r"checkpoint, the shape in current model is"):
        avatar.load_avatar(path)


# ------------------------------------- issue 21.3: a checkpoint's dataset is not followed anywhere

def test_a_checkpoint_names_its_dataset_relative_to_itself(saved, sphere):
    payload = torch.load(saved, weights_only=True)
    assert not Path(payload["dataset"]).is_absolute()
    assert (saved.parent / payload["dataset"]).resolve() == sphere.root.resolve()
    assert Dataset.named_by(saved, payload).digest == sphere.digest


def test_a_checkpoint_naming_another_folder_is_refused_before_it_is_read(capsys, saved, sphere,
                                                                         tmp_path, monkeypatch):
    """Issue 21.3: a checkpoint (valid digest) whose dataset field names another dataset, /etc
    or ../../../../etc: evaluate refuses it in one line, opening nothing there but the other
    dataset's dataset.json (whose digest is compared)."""
    import builtins

    other = write_sphere_dataset(tmp_path / "other", size=24, frames=9)
    opened = []
    real_open = builtins.open
    monkeypatch.setattr(builtins, "open", lambda file, *a, **k: (
        opened.append(str(file)), real_open(file, *a, **k))[1])
    for name in (str(other), os.path.relpath(other, tmp_path), "/etc", "../../../../etc"):
        path = _resaved(saved, tmp_path / "checkpoint.pt", dataset=name)
        code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=evaluate",
                                f"avatar={path}", "evaluate.max_frames=1",
                                "evaluate.max_novel_views=1")
        assert code == 2 and err.count("roundtable: error: ") == 1, err[-2000:]
        assert f"checkpoint {path} names" in err and "give the dataset" in err, err
        assert not [f for f in opened if f.startswith("/etc") or
                    f.startswith(str(other)) and f != str(other / "dataset.json")]


# --------------------------------------------- issue 21.6: what a run saves is checked first

def _damaged_face_model(path, how):
    if how == "object array":
        np.savez(path, format=np.array("roundtable-face-model"), version=np.array(1),
                 mean=np.array([object()] * 3, dtype=object))
    elif how == "text":
        path.write_text("mean: [0, 0, 0]\n")
    else:  # a zip cut short
        data = path.read_bytes()
        path.write_bytes(data[:len(data) // 2])


@pytest.mark.parametrize("how", ["object array", "text", "truncated"])
def test_a_bad_face_model_is_refused_before_the_first_step(capsys, tmp_path, sphere,
                                                            monkeypatch, how):
    """Issue 21.6: a damaged face_model.npz in the dataset failed only at the first checkpoint
    save, after all the steps, with a traceback: now one line naming it, before step one."""
    from framework.training.trainer import Trainer

    dataset = Path(shutil.copytree(sphere.root, tmp_path / "dataset"))
    _damaged_face_model(dataset / "face_model.npz", how)
    steps = []
    real_step = Trainer.train_step
    monkeypatch.setattr(Trainer, "train_step", lambda self: (steps.append(self.step),
                                                             real_step(self))[1])
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={dataset}", "train.steps=2", *TINY_MODEL)
    _assert_success_or_one_error_line(code, err)
    assert code == 2 and f"face model {dataset / 'face_model.npz'}" in err, err[-2000:]
    assert steps == []


# -------------------- issue 21.9: damaged fields under a valid digest: one line naming the field

def _first(payload):
    return next(iter(payload["model"]))


DAMAGED_FIELDS = {
    "no aabb": ({"aabb": DROP}, "aabb is missing"),
    "a string for an int": ({"step": "3"}, "step is str '3', expected a step count"),
    "a list for a tensor": ({"aabb": [-1, -1, -1, 1, 1, 1]}, "aabb is list"),
    "a non-dict state": ({"model": [1, 2]}, "model is list"),
    "inf": ({"expression_mean": lambda p: p["expression_mean"] * float("inf")},
            "expression_mean is a tensor [3] of torch.float32, expected 3 finite numbers"),
    "a zero std": ({"expression_std": lambda p: p["expression_std"] * 0},
                   "expression_std is a tensor [3] of torch.float32, expected 3 finite numbers "
                   "above 0"),
    "a shape mismatch": ({"model": lambda p: {**p["model"], _first(p): torch.zeros(2, 5)}},
                         "model does not fit its model config: size mismatch for "),
}


@pytest.mark.parametrize("case", sorted(DAMAGED_FIELDS))
def test_a_damaged_field_under_a_valid_digest_is_one_line(capsys, saved, tmp_path, case):
    changes, message = DAMAGED_FIELDS[case]
    path = _resaved(saved, tmp_path / "checkpoint.pt", **changes)
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=evaluate",
                            f"avatar={path}", "evaluate.max_frames=1")
    _assert_success_or_one_error_line(code, err)
    assert code == 2 and f"checkpoint {path}" in err and message in err, err[-2000:]
    assert "Error(s) in loading" not in err and "\n\t" not in err


@pytest.mark.parametrize("changes, message", [
    ({"optimizer": lambda p: {**p["optimizer"], "param_groups": [
        {**p["optimizer"]["param_groups"][0], "params": [0]}]}},
     "optimizer does not fit its model config: loaded state dict contains a parameter group "
     "that doesn't match the size of optimizer's group"),
    ({"rng_torch": torch.zeros(10, dtype=torch.uint8)}, "rng_torch is not an RNG state"),
    ({"rng_batch": torch.zeros(3)}, "rng_batch is a tensor [3] of torch.float32, expected an "
                                    "RNG state"),
])
def test_a_damaged_resume_state_is_one_line(capsys, saved, sphere, tmp_path, changes,
                                            message):
    path = _resaved(saved, tmp_path / "checkpoint.pt", **changes)
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={sphere.root}", f"train.checkpoint={path}",
                            "train.resume=true", "train.steps=1", *TINY_MODEL)
    _assert_success_or_one_error_line(code, err)
    assert code == 2 and f"checkpoint {path}" in err and message in err, err[-2000:]


# ------------------------------- issue 21.10: every JSON read is bounded in depth and size

DEEP = b"[" * 100_000


def test_deeply_nested_or_non_utf8_json_is_one_line_wherever_it_is_read(capsys, tmp_path,
                                                                         sphere):
    """``[[[[...`` in dataset.json, export.json and a sweep's metrics.json (a RecursionError
    before), and a metrics.json that is not UTF-8 (a UnicodeDecodeError): one line each."""
    from framework.inference.onnx_export import read_manifest

    dataset = Path(shutil.copytree(sphere.root, tmp_path / "dataset"))
    (dataset / "dataset.json").write_bytes(DEEP)
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={dataset}", "train.steps=1", *TINY_MODEL)
    _assert_success_or_one_error_line(code, err)
    assert code == 2 and "nests 100000 levels deep; at most 64 are read" in err
    (tmp_path / "export.json").write_bytes(DEEP)
    with pytest.raises(InputError, match="export.json nests 100000 levels deep"):
        read_manifest(tmp_path)
    for content, message in ((DEEP, "nests 100000 levels deep"),
                             (b'{"psnr_val": "\xff"}', "is not UTF-8 text (byte 14)")):
        job = tmp_path / "sweep" / "0"
        job.mkdir(parents=True, exist_ok=True)
        (job / "metrics.json").write_bytes(content)
        code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/report", "task=report",
                                f"sweep_dir={tmp_path / 'sweep'}")
        _assert_success_or_one_error_line(code, err)
        assert code == 2 and f"metrics {job / 'metrics.json'} {message}" in err, err[-2000:]


def test_the_json_reader_bounds_size_and_finds_depth_outside_strings(tmp_path):
    from framework.core.jsonread import nesting_depth, parse_json, read_json

    assert nesting_depth(b'{"a": [[1], {"b": "[[[[\\"[["}]}') == 3
    assert parse_json(b'{"a": [[1]]}', "x") == {"a": [[1]]}
    (tmp_path / "big.json").write_bytes(b"[" + b"0," * 600 + b"0]")
    with pytest.raises(InputError, match=r"big.json is larger than 0 MiB"):
        read_json(tmp_path / "big.json", "metrics", max_bytes=1000)
    with pytest.raises(InputError, match="x is not valid JSON"):
        parse_json(b'{"a": ', "x")


def test_the_depth_check_streams_and_a_parse_out_of_memory_is_one_line(monkeypatch):
    """Issue 32: the depth check took 22 bytes per byte of input (a traceback for a 626 MB
    dataset.json under ``ulimit -v``); chunked, it needs a few MiB whatever the size, and
    finds the same depth whichever chunk a string, an escape or a bracket falls in. A parse
    that runs out of memory is one line."""
    import tracemalloc

    from framework.core import jsonread

    data = b'{"a": [' + b'[1, "]]"],' * 2_000_000 + b'[[[1]]]]}'  # 20 MB
    tracemalloc.start()
    try:
        assert jsonread.nesting_depth(data) == 5
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2 ** 20, peak  # 20 MB of input
    for text, depth in ((b"[" * 70 + b"]" * 70, 70), (b'{"a": [[1], {"b": "[[[[\\"[["}]}', 3),
                        (b'["\\\\", [1]]', 2), (b'["a\\\\\\"[", 1]', 1)):
        for chunk in (1, 2, 3, 5, 2 ** 18):  # what is open carried from chunk to chunk
            assert jsonread.nesting_depth(text, chunk=chunk) == depth, (text, chunk)

    def no_memory(text):
        raise MemoryError

    monkeypatch.setattr(jsonread.json, "loads", no_memory)
    with pytest.raises(InputError, match="x .0 MiB. is more JSON than the memory available"):
        jsonread.parse_json(b"[1]", "x")


# ------------------------------------------- issue 21.12: a huge seed, Ctrl-C mid-write

def test_a_seed_beyond_64_bits_is_one_line(capsys, tmp_path, sphere):
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={sphere.root}", "train.steps=1", f"seed={2 ** 65}",
                            *TINY_MODEL)
    _assert_success_or_one_error_line(code, err)
    assert code == 2 and f"seed={2 ** 65}: must be an integer in [0, 2^63)" in err


def test_ctrl_c_during_a_checkpoint_write_names_the_last_checkpoint(capsys, tmp_path, sphere,
                                                                     monkeypatch):
    """Issue 21.12: Ctrl-C while the second checkpoint is written (after step 2): one line
    naming the checkpoint on disk (step 1), which is whole; no temporary is left."""
    from framework.core import checkpoint

    real_save, calls = torch.save, []

    def interrupted_save(obj, f, *args, **kwargs):
        calls.append(f)
        real_save(obj, f, *args, **kwargs)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", interrupted_save)
    try:
        code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                                f"train.dataset={sphere.root}", "train.steps=3",
                                *TINY_MODEL, "train.checkpoint_every=1")
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C escaped as a KeyboardInterrupt traceback")
    path = tmp_path / "run" / "checkpoint.pt"
    assert code == 130 and err.count("roundtable: error: ") == 1 and "Traceback" not in err
    assert f"interrupted at step 2; last checkpoint at step 1: {path}" in err, err[-2000:]
    assert checkpoint.load(path)["step"] == 1
    assert _temporaries(path.parent) == []


# ------------------------------------------------------- issue 21.13: clearer refusals

@pytest.mark.parametrize("damage, message", [
    (lambda m: m["frames"][1].update(id=m["frames"][0]["id"]), "frame id 0 is used by 2 frames"),
    (lambda m: m.update(scene_aabb=[-1e30] * 3 + [1e30] * 3), "scene_aabb [-1e+30, "),
    (lambda m: m["frames"][0].update(confidence=5), "frames[0] (id 0).confidence=5: must be in"),
])
def test_implausible_dataset_values_are_refused(tmp_path, sphere, damage, message):
    dataset = Path(shutil.copytree(sphere.root, tmp_path / "dataset"))
    meta = json.loads((dataset / "dataset.json").read_text())
    damage(meta)
    (dataset / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(InputError, match=re.escape(message)):
        Dataset.load(dataset)


def test_a_folder_as_checkpoint_is_named_as_one(saved):
    from framework.core import checkpoint

    with pytest.raises(InputError, match=f"checkpoint {saved.parent} is a folder, not a "
                                         f"checkpoint file \\(it holds {saved}: give that\\)"):
        checkpoint.load(saved.parent)


def test_a_camera_path_gets_the_dataset_camera_checks(tmp_path):
    """Issue 21.13: a non-rigid camera 1e9 m away in render.camera_path rendered with rc 0."""
    from framework.geometry.cameras import intrinsics_from_fov, look_at
    from framework.inference.render_outputs import camera_path_cameras

    K = intrinsics_from_fov(30.0, 16, 16).tolist()
    good = look_at(np.array([0.0, 0.0, -0.6]), np.zeros(3))
    far = good.copy()
    far[:3, 3] = 1e9
    sheared = good.copy()
    sheared[0, 1] += 0.5
    path = tmp_path / "path.json"
    path.write_text(json.dumps([{"intrinsics": K, "camera_to_head": good.tolist()}]))
    assert len(camera_path_cameras(str(path))) == 1
    for camera, message in ((far, "translation"), (sheared, "is not a rigid transform")):
        path.write_text(json.dumps([{"intrinsics": K, "camera_to_head": good.tolist()},
                                    {"intrinsics": K, "camera_to_head": camera.tolist()}]))
        with pytest.raises(InputError, match=f"camera path {path}: \\[1\\].camera_to_head.*"
                                             f"{message}"):
            camera_path_cameras(str(path))


def test_preprocess_into_an_existing_dataset_needs_overwrite(capsys, tmp_path, sphere):
    """Issue 21.13: task=preprocess replaced an existing dataset without the guard task=train
    has for checkpoints; data.overwrite=true replaces it."""
    dataset = Path(shutil.copytree(sphere.root, tmp_path / "dataset"))
    before = (dataset / "dataset.json").read_bytes()
    args = [f"hydra.run.dir={tmp_path}/run", "task=preprocess", "data=synthetic",
            "data.num_frames=4", "data.image_size=16", "task.novel_every=0", "pose=landmark",
            f"data.dataset_dir={dataset}"]
    code, _, err = run_main(capsys, *args)
    _assert_success_or_one_error_line(code, err)
    assert code == 2 and f"{dataset} already holds a dataset: replace it with " \
        "data.overwrite=true" in err
    assert (dataset / "dataset.json").read_bytes() == before
    code, _, err = run_main(capsys, *args, "data.overwrite=true")
    assert code == 0, err[-2000:]
    assert (dataset / "dataset.json").read_bytes() != before


# ------------------------------------------------------------ issue 21.7: a full disk

def _disk_with(free):
    real = shutil.disk_usage

    def disk_usage(path):
        return real(path)._replace(free=free)
    return disk_usage


def test_a_full_disk_is_refused_at_start_up(capsys, tmp_path, sphere, monkeypatch):
    """Issue 21.7: at 100% full the start-up probe passed (an empty file fits) and Hydra then
    failed with OSError Errno 28; now one line naming the folder, before the run folder."""
    monkeypatch.setattr(shutil, "disk_usage", _disk_with(0))
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={sphere.root}", "train.steps=1", *TINY_MODEL)
    _assert_success_or_one_error_line(code, err)
    assert code == 2 and f"hydra.run.dir: no space left on {tmp_path}" in err, err[-2000:]
    assert not (tmp_path / "run").exists()


def test_a_disk_too_small_for_the_checkpoint_is_refused_at_start_up(capsys, tmp_path, sphere,
                                                                     monkeypatch):
    """The checkpoint's size (weights, Adam's moments, buffers: sized on the meta device) is
    checked against the free space before training: here about 2.6 MiB, 1.5 MiB free."""
    monkeypatch.setattr(shutil, "disk_usage", _disk_with(3 * 2 ** 19))
    model = [o for o in TINY_MODEL if not o.startswith("encoder.log2_table_size=")]
    code, _, err = run_main(capsys, f"hydra.run.dir={tmp_path}/run", "task=train",
                            f"train.dataset={sphere.root}", "train.steps=1", *model,
                            "encoder.log2_table_size=16")
    _assert_success_or_one_error_line(code, err)
    needed = re.search(r"train.checkpoint: no space left on .*: its checkpoint \(weights, "
                       r"Adam's two moments, buffers\) needs ([\d.]+) MiB, 1.5 MiB are free", err)
    assert code == 2 and needed and float(needed.group(1)) > 1.5, err[-2000:]


def test_a_disk_filling_up_during_a_write_is_one_line(tmp_path, monkeypatch):
    """A checkpoint save on a full disk (torch: "basic_ios::clear: iostream error") and any
    other atomic write failing with ENOSPC: "no space left on <folder>", nothing left behind."""
    import errno

    from framework.core import checkpoint

    def full(*args, **kwargs):
        raise RuntimeError("[enforce fail at inline_container.cc:664] . unexpected pos 64 vs 0"
                           "basic_ios::clear: iostream error")

    monkeypatch.setattr(torch, "save", full)
    monkeypatch.setattr(shutil, "disk_usage", _disk_with(1000))
    with pytest.raises(InputError, match=f"no space left on {tmp_path}: checkpoint.pt was not "
                                         "written"):
        checkpoint.save(tmp_path / "checkpoint.pt", {"model": {"w": torch.zeros(1000)}})

    def enospc(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", enospc)
    with pytest.raises(InputError, match=f"no space left on {tmp_path}: metrics.json was not "
                                         "written"):
        io.write_json(tmp_path / "metrics.json", {"a": 1})
    assert list(tmp_path.iterdir()) == []


def test_a_dataset_written_onto_a_full_disk_is_one_line(tmp_path, monkeypatch):
    """Issue 32: task=preprocess on a disk with ~1 MB free ended in ``OSError: [Errno 28]``
    from dataset.json's write: the folder's writer names the disk, the old dataset intact."""
    import errno

    write_sphere_dataset(tmp_path / "sphere", size=16, frames=4)
    before = (tmp_path / "sphere" / "dataset.json").read_bytes()

    def enospc(self, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_text", enospc)
    with pytest.raises(InputError, match=f"no space left on {tmp_path}: sphere was not written"):
        write_sphere_dataset(tmp_path / "sphere", size=16, frames=4)
    assert (tmp_path / "sphere" / "dataset.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sphere", "sphere_face_model.npz"]


# ------------------------------------------ issue 21.8: one bad sweep job, the others run

def test_a_bad_sweep_job_does_not_stop_the_sweep(capsys, tmp_path, sphere):
    """``-m train.lr=0.01,-1,0.02``: the job after the bad one ran too; the bad one is one line
    naming it, kept in its error.txt and listed when the sweep ends (exit code 2)."""
    model = [o for o in TINY_MODEL if not o.startswith("train.lr=")]
    code, _, err = run_main(capsys, "-m", f"hydra.sweep.dir={tmp_path}/sweep",
                            "hydra.sweep.subdir=${hydra.job.num}", "task=train",
                            f"train.dataset={sphere.root}", "train.steps=1", *model,
                            "train.lr=0.01,-1,0.02")
    jobs = sorted(p.name for p in (tmp_path / "sweep").iterdir() if p.is_dir())
    assert "Traceback" not in err and code == 2, err[-3000:]
    assert [(tmp_path / "sweep" / j / "metrics.json").is_file() for j in jobs] == \
        [True, False, True], jobs
    error = (tmp_path / "sweep" / jobs[1] / "error.txt").read_text()
    assert error.startswith("job 1 (") and "train.lr=-1" in error and "train.lr" in error
    assert f"roundtable: error: {error.strip()}" in err
    assert f"roundtable: sweep: 1 job(s) failed:\n  {error.strip()}" in err


# ---------------- issue 21: the property tests extend to export.json, face_model.npz and
# camera paths (the server's JSON: tests/test_serve.py)

@pytest.fixture(scope="module")
def export_of_saved(saved, tmp_path_factory):
    """An ONNX export of ``saved`` (a rigid model: radiance.onnx and density.onnx)."""
    from framework.rendering.avatar import load_avatar
    from framework.inference.onnx_export import export_onnx

    out = tmp_path_factory.mktemp("export") / "onnx"
    export_onnx(load_avatar(saved).graph, out, verify_samples=256)
    return out


@PROPERTY
@given(data=st.data())
def test_a_damaged_export_json_loads_or_fails_with_one_line(tmp_path, saved, export_of_saved,
                                                            data):
    """export.json damaged anywhere: the ONNX backend is refused with a RoundtableError (one
    line), or it loads and computes the checkpoint's radiance, never another exception."""
    import tempfile

    from framework.core.config import InferenceConfig
    from framework.core.errors import RoundtableError
    from framework.rendering.avatar import load_avatar
    from framework.inference.onnx_export import use_backend

    root = Path(shutil.copytree(export_of_saved, Path(tempfile.mkdtemp(dir=tmp_path)) / "x"))
    manifest = json.loads((root / "export.json").read_text())
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        mutate(data, manifest)
    (root / "export.json").write_text(json.dumps(manifest))
    avatar = load_avatar(saved)
    try:
        use_backend(avatar, InferenceConfig(backend="onnx", onnx_model=str(root)))
    except RoundtableError as err:
        assert "\n" not in str(err)
        return
    assert avatar.graph.backend is not None  # loaded: check_matches ran on random samples


@PROPERTY
@given(damage=st.one_of(
    st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1,
             max_size=4),
    st.floats(0, 1, exclude_max=True)))
def test_a_damaged_face_model_trains_or_fails_with_one_line(tmp_path, sphere, damage):
    """face_model.npz with bytes overwritten (or cut short): training refuses it before step
    one (one line naming it), or the face model it carries is one the live path can use."""
    import tempfile

    from framework.core.errors import RoundtableError
    from framework.data.face_model import FaceModel
    from framework.training.trainer import Trainer
    from tests.sphere_dataset import make_cfg

    work = Path(tempfile.mkdtemp(dir=tmp_path))
    dataset = Path(shutil.copytree(sphere.root, work / "dataset"))
    data = bytearray((dataset / "face_model.npz").read_bytes())
    if isinstance(damage, float):
        data = data[:int(damage * len(data))]
    else:
        for where, byte in damage:
            data[int(where * len(data))] = byte
    (dataset / "face_model.npz").write_bytes(bytes(data))
    loaded = Dataset.load(dataset)
    try:
        trainer = Trainer(make_cfg(loaded, work), loaded, work, "cpu")
    except RoundtableError as err:
        assert "\n" not in str(err) and "face_model.npz" in str(err)
        return
    FaceModel.from_arrays(trainer.face_model)


@PROPERTY
@given(data=st.data())
def test_a_damaged_camera_path_is_read_or_fails_with_one_line(tmp_path, sphere, data):
    """A render.camera_path damaged anywhere: one line, or cameras that pass the dataset's
    camera checks."""
    import tempfile

    from framework.core.errors import RoundtableError
    from framework.data.dataset import check_camera
    from framework.inference.render_outputs import camera_path_cameras

    cameras = [{"camera_to_head": c.tolist(), "intrinsics": k.tolist()}
               for c, k in zip(sphere.cameras()[:3], sphere.intrinsics()[:3])]
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        mutate(data, cameras)
    path = Path(tempfile.mkdtemp(dir=tmp_path)) / "path.json"
    path.write_text(json.dumps(cameras))
    try:
        read = camera_path_cameras(str(path))
    except RoundtableError as err:
        assert "\n" not in str(err)
        return
    for K, c2h in read:
        check_camera(c2h.astype(np.float64), K.astype(np.float64), "read back")
