"""data.cache_dir: the main job preprocesses a given input once; any change misses the cache."""

import json
import os

import pytest
from omegaconf import OmegaConf

from framework.data.cache import cached_dataset, dataset_key
from tests.conftest import compose

DATA = ["data=synthetic", "data.num_frames=6", "data.width=96", "data.height=72",
        "data.image_size=24", "pose=landmark"]


def _fake_dataset(path):
    path.mkdir(parents=True)
    (path / "dataset.json").write_text(json.dumps({"built": str(path)}))


def test_key_ignores_where_it_is_written_and_follows_everything_else(tmp_path):
    data = OmegaConf.create({"name": "synthetic", "image_size": 48, "dataset_dir": None,
                             "cache_dir": None})
    pose = {"name": "landmark"}
    key = dataset_key(data, pose, {"correction": True})
    moved = OmegaConf.merge(data, {"dataset_dir": "/x", "cache_dir": "/y"})
    assert dataset_key(moved, pose, {"correction": True}) == key
    assert dataset_key(OmegaConf.merge(data, {"image_size": 32}), pose,
                       {"correction": True}) != key
    assert dataset_key(data, {"name": "threedmm"}, {"correction": True}) != key
    assert dataset_key(data, pose, {"correction": False}) != key


def test_a_video_source_that_changes_on_disk_gets_a_new_key(tmp_path):
    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"0" * 10)
    data = {"name": "video", "source": str(clip)}
    before = dataset_key(data, None, None)
    clip.write_bytes(b"0" * 11)
    os.utime(clip, ns=(1, 1))
    assert dataset_key(data, None, None) != before


def test_miss_builds_once_then_hits_and_a_failed_build_leaves_nothing(tmp_path):
    calls = []

    def build(path):
        calls.append(path)
        _fake_dataset(path)

    first, hit = cached_dataset(tmp_path, "k1", build)
    assert not hit and (first / "dataset.json").is_file() and first == tmp_path / "k1"
    again, hit = cached_dataset(tmp_path, "k1", build)
    assert hit and again == first and len(calls) == 1

    def broken(path):
        path.mkdir()
        raise RuntimeError("preprocessing failed")

    with pytest.raises(RuntimeError, match="preprocessing failed"):
        cached_dataset(tmp_path, "k2", broken)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k1"]  # no partial entry, no temp


def test_a_cache_dir_that_cannot_be_created_fails_clearly(tmp_path):
    from framework.core.errors import InputError

    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(InputError, match="data.cache_dir=.*cannot be used"):
        cached_dataset(blocker / "cache", "k", _fake_dataset)


def test_losing_a_race_keeps_the_winners_entry(tmp_path):
    def build_while_another_job_finishes(path):
        _fake_dataset(tmp_path / "k")  # the other job's rename lands first
        _fake_dataset(path)

    entry, hit = cached_dataset(tmp_path, "k", build_while_another_job_finishes)
    assert not hit
    assert json.loads((entry / "dataset.json").read_text())["built"] == str(tmp_path / "k")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k"]


def test_main_job_preprocesses_once_per_distinct_input(tmp_path):
    from framework.tasks.main import MainTask

    cache = tmp_path / "cache"
    results = []
    for size in (24, 24, 32):
        cfg = compose(DATA + [f"data.image_size={size}", f"data.cache_dir={cache}"])
        path, metrics = MainTask.preprocess(cfg, tmp_path / f"run{len(results)}")
        results.append((path, metrics["preprocess_cache_hit"]))
        assert cfg.data.dataset_dir is None and (path / "dataset.json").is_file()
    (a, hit_a), (b, hit_b), (c, hit_c) = results
    assert (hit_a, hit_b, hit_c) == (0.0, 1.0, 0.0)
    assert a == b != c and a.parent == c.parent == cache
