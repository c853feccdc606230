"""``task=main`` (the default job): the whole pipeline on the configured data.

preprocess (the synthetic talking head by default, or ``data=video data.source=<clip>``) ->
train -> evaluate on held-out frames (and ground-truth novel views) -> render the round-table
views. Each stage writes into its own sub-directory of the run; the headline metrics are printed.
The metrics are the stages' own keys: evaluation's are listed in ``framework/tasks/evaluate.py``
(held-out = the last 10% of the clip; PSNR/SSIM over the whole crop and over the mask).
"""

from pathlib import Path
from typing import Dict

from framework.core import registry
from framework.core.config import device_of
from framework.core.contracts import Task
from framework.core.registry import register


@register("task", "main")
class MainTask(Task):
    """Preprocess -> train -> evaluate -> render, in one run directory."""

    def check(self, cfg, output_dir):
        from framework.inference.render_outputs import check_render_size
        from framework.training.trainer import check_training

        if not cfg.train.dataset:
            registry.build("task", {"name": "preprocess"}).check(cfg, output_dir)
        check_training(cfg, Path(output_dir) / "train")
        check_render_size(cfg)

    def run(self, cfg, output_dir):
        from framework.data.dataset import Dataset
        from framework.inference.loading import load_for_inference
        from framework.inference.evaluation import headline
        from framework.inference.render_outputs import render_all
        from framework.inference.scorecard import scorecard
        from framework.training.trainer import Trainer

        output_dir = Path(output_dir)
        stages = {name: output_dir / name for name in ("preprocess", "train", "evaluate", "render")}
        for path in stages.values():
            path.mkdir(parents=True, exist_ok=True)
        if cfg.train.dataset:
            dataset_dir, metrics = Path(cfg.train.dataset), {}
        else:
            dataset_dir, metrics = self.preprocess(cfg, stages["preprocess"])
        dataset = Dataset.load(dataset_dir)
        trainer = Trainer(cfg, dataset, stages["train"], device_of(cfg))
        metrics.update(trainer.run())
        avatar, renderer = load_for_inference(trainer.ckpt_path, cfg)
        scores, warning = scorecard(avatar, renderer, dataset, stages["evaluate"], cfg)
        metrics.update(scores)
        metrics.update(render_all(avatar, renderer, cfg.render, stages["render"]))
        print(headline(metrics, output_dir))
        if warning:
            print(warning)
        return metrics

    @staticmethod
    def preprocess(cfg, stage_dir: Path) -> "tuple[Path, Dict[str, float]]":
        """The dataset directory (framework/data/cache.py ``dataset_location``: built, or the
        ``data.cache_dir`` entry reused) and the ``preprocess_*`` metrics."""
        from framework.data.cache import dataset_location

        preprocess = registry.build("task", {"name": "preprocess"})
        metrics: Dict[str, float] = {}

        def build(dataset_dir: Path) -> None:
            metrics.update({f"preprocess_{k}": v for k, v in
                            preprocess.write(cfg, dataset_dir, stage_dir).items()})

        dataset_dir, hit = dataset_location(cfg, preprocess.cfg, stage_dir, build)
        if hit is not None:
            metrics["preprocess_cache_hit"] = float(hit)
        return dataset_dir, metrics
