"""Reuse a preprocessed dataset when the same data is asked for again (``data.cache_dir``).

Why: a sweep's jobs differ in the model, not in the data, yet every main job would preprocess
the clip again (about 45 s for the default synthetic head on 2 CPU cores, minutes for a long
video). The cache is content-addressed: the key hashes everything that decides the dataset --
the resolved data config (its ``dataset_dir``/``cache_dir`` excluded), the pose estimator's
config, the preprocess task's options, the dataset format version, Roundtable's version, and
for a file source its size and modification time -- so a changed input never hits an old entry.

An entry is built in a private temporary directory and renamed into place; it is never replaced.
Parallel jobs that miss together each build one; the first rename wins and the others discard
theirs, so a reader never sees a half-written or swapped dataset. Code changes to preprocessing
within one Roundtable version are not in the key: clear the cache directory after such a change.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable, Dict, Optional

from omegaconf import DictConfig, OmegaConf

from framework.data.dataset import VERSION
from framework.core.errors import InputError


def _plain(node: Any) -> Any:
    if isinstance(node, DictConfig):
        return OmegaConf.to_container(node, resolve=True)
    if dataclasses.is_dataclass(node) and not isinstance(node, type):
        return dataclasses.asdict(node)
    return node


def dataset_key(data: Any, pose: Any, preprocess: Any) -> str:
    """The cache key (hex) of the dataset that ``data`` + ``pose`` + ``preprocess`` produce."""
    import framework

    described: Dict[str, Any] = {k: v for k, v in _plain(data).items()
                                 if k not in ("dataset_dir", "cache_dir", "overwrite")}
    source = described.get("source")
    if isinstance(source, str) and Path(source).is_file():
        stat = Path(source).stat()
        described["source_file"] = [str(Path(source).resolve()), stat.st_size,
                                    stat.st_mtime_ns]
    payload = {"data": described, "pose": _plain(pose), "preprocess": _plain(preprocess),
               "dataset_format": VERSION, "roundtable": framework.__version__}
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def cached_dataset(cache_dir: Path, key: str, build: Callable[[Path], None]) -> "tuple[Path, bool]":
    """The entry for ``key`` under ``cache_dir``, built by ``build(tmp_dir)`` on a miss.

    Returns ``(path, hit)``. ``build`` writes a complete dataset into the directory it is given.
    """
    entry = Path(cache_dir) / key
    if (entry / "dataset.json").is_file():
        return entry, True
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise InputError(f"data.cache_dir={cache_dir} cannot be used: {err.strerror or err}; "
                         "point it at a writable directory (or null: no cache)") from None
    tmp = entry.with_name(f".{key}.building-{uuid.uuid4().hex[:8]}")
    try:
        build(tmp)
        try:
            tmp.rename(entry)
        except OSError:
            if not (entry / "dataset.json").is_file():  # not a lost race: a real failure
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return entry, False


def dataset_location(cfg: DictConfig, preprocess: Any, stage_dir: Path,
                     build: Callable[[Path], None]) -> "tuple[Path, Optional[bool]]":
    """Where the main job's dataset is, built by ``build(dir)`` unless the cache holds it:
    ``data.dataset_dir`` (else ``<stage_dir>/dataset``) without ``data.cache_dir``, the cache
    entry of ``cfg.data`` + ``cfg.pose`` + the preprocess options ``preprocess`` with it.
    Returns ``(dir, hit)``; ``hit`` is None without a cache."""
    cache_dir = cfg.data.get("cache_dir")
    if not cache_dir:
        dataset_dir = Path(cfg.data.dataset_dir or Path(stage_dir) / "dataset")
        build(dataset_dir)
        return dataset_dir, None
    key = dataset_key(cfg.data, cfg.get("pose"), preprocess)
    dataset_dir, hit = cached_dataset(Path(cache_dir), key, build)
    if hit:
        print(f"preprocess: reusing {dataset_dir} (data.cache_dir)")
    return dataset_dir, hit
