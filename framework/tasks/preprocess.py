"""``task=preprocess``: a clip (real video or the synthetic head) -> a Roundtable dataset.

The pipeline is ``framework/data/capture.py``; this adapter resolves ``data``, builds ``pose``
(``threedmm`` by default) and names the output (``data.dataset_dir``, else ``<run dir>/dataset``).
"""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path
from typing import Dict

import framework.data.video  # noqa: F401  (stores schema/data/video before Hydra composes)
from framework.core import registry
from framework.core.contracts import Task
from framework.core.errors import ConfigError
from framework.core.registry import register
from framework.data.capture import CaptureOptions

if importlib.util.find_spec("framework.data.synthetic") is not None:
    import framework.data.synthetic  # noqa: F401  (schema/data/synthetic)


@register("task", "preprocess")
class PreprocessTask(Task):
    """Clip -> landmarks -> face model -> pose -> correction -> masks -> crops -> dataset."""

    Config = CaptureOptions

    def check(self, cfg, output_dir) -> None:
        """An unwritable output, and (like ``task=train`` with a checkpoint) a dataset already
        there: preprocessing would replace it without a word."""
        from framework.core.io import require_writable

        data = cfg.get("data")
        dataset_dir = data and data.get("dataset_dir")
        if dataset_dir:
            require_writable("data.dataset_dir", Path(dataset_dir).parent)
        out = Path(dataset_dir or Path(output_dir) / "dataset")
        if (out / "dataset.json").is_file() and not (data and data.get("overwrite")):
            raise ConfigError(f"{out} already holds a dataset: replace it with "
                              "data.overwrite=true, or preprocess into another data.dataset_dir "
                              "/ hydra.run.dir")

    def run(self, cfg, output_dir) -> Dict[str, float]:
        data = cfg.get("data")
        dataset_dir = data and data.get("dataset_dir")
        return self.write(cfg, Path(dataset_dir or Path(output_dir) / "dataset"), output_dir)

    def write(self, cfg, out: Path, output_dir) -> Dict[str, float]:
        """Preprocess ``cfg.data`` into ``out`` (the run's plots go to ``output_dir``): what
        ``run`` does, for a caller that chose the dataset directory (the main job)."""
        from omegaconf import OmegaConf

        from framework.data.capture import capture_dataset
        from framework.data.schema import resolve_data_config

        if cfg.get("data") is None:
            raise ConfigError("task=preprocess needs a data source: data=video "
                              "data.source=<clip> or data=synthetic")
        if cfg.get("pose") is None:
            raise ConfigError("task=preprocess needs a pose estimator: pose=<name>")
        data = resolve_data_config(cfg.data)
        estimator = registry.build("pose", cfg.pose, where="pose")
        started = time.perf_counter()
        metrics = capture_dataset(self.cfg, data, estimator, Path(out), Path(output_dir),
                                  OmegaConf.to_container(cfg, resolve=True))
        metrics["seconds"] = time.perf_counter() - started
        print(f"preprocess: wrote {out} ({metrics['frames']} frames, "
              f"{metrics['skipped_frames']} skipped, {metrics['excluded_frames']} excluded) in "
              f"{metrics['seconds']:.1f} s")
        return metrics
