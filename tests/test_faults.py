"""Faults (issue 16): writes that survive a kill or a power cut, and random damage to the
files users hand us, which ends in success or one ``roundtable: error:`` line, never a traceback.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from framework.core import io
from framework.data.dataset import Dataset
from tests.conftest import run_killed, run_main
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

#: what a damaged or hostile dataset.json may hold in place of a value
JUNK = st.sampled_from([None, True, -1, 0, 0.5, 1e30, -1e300, float("nan"), float("inf"), "",
                        "x", "../outside.png", "/etc/passwd", [], {}, [1, 2], [[0] * 4] * 4])
#: property tests run in CI: few, fixed examples (every run tries the same ones)
PROPERTY = settings(max_examples=12, derandomize=True, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


def _assert_success_or_one_error_line(code: int, err: str) -> None:
    assert "Traceback" not in err and "Error executing job" not in err, err[-3000:]
    errors = [line for line in err.splitlines() if line.startswith("roundtable: error: ")]
    assert code == 0 and not errors or code == 2 and len(errors) == 1, (code, err[-3000:])


def _mutate(data, node):
    """Replace or delete one value somewhere in the JSON tree ``node`` (in place), most often
    deep inside it (a frame's camera, a path), where the checks are least obvious."""
    while True:
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        key = keys[data.draw(st.integers(0, len(keys) - 1), label="key")]
        child = node[key]
        if not (isinstance(child, (dict, list)) and child) or \
                data.draw(st.integers(0, 3), label="stop here") == 3:
            break
        node = child
    if isinstance(node, dict) and data.draw(st.booleans(), label="delete"):
        del node[key]
    else:
        node[key] = data.draw(JUNK, label="value")


@PROPERTY
@given(data=st.data())
def test_a_damaged_dataset_json_trains_or_fails_with_one_line(capsys, tmp_path, sphere, data):
    import tempfile

    work = tempfile.mkdtemp(dir=tmp_path)
    dataset = Path(shutil.copytree(sphere.root, f"{work}/dataset"))
    meta = json.loads((dataset / "dataset.json").read_text())
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        _mutate(data, meta if data.draw(st.integers(0, 3)) == 3 else meta["frames"])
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
                            f"evaluate.checkpoint={path}", "evaluate.max_frames=1",
                            "evaluate.max_novel_views=1")
    _assert_success_or_one_error_line(code, err)
    if code == 0:
        loaded, original = (torch.load(p, weights_only=True)["model"] for p in (path, saved))
        assert loaded.keys() == original.keys()
        assert all(torch.equal(loaded[k], original[k]) for k in original)
