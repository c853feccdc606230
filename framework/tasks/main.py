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
        from framework.inference.avatar import load_for_inference
        from framework.data.dataset import Dataset
        from framework.inference.evaluation import evaluate, headline
        from framework.inference.seat_scores import score_seats
        from framework.inference.test_time_fit import refined_scores
        from framework.inference.render_outputs import render_all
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
        metrics.update(evaluate(avatar, renderer, dataset, stages["evaluate"],
                                cfg.evaluate.max_frames, cfg.evaluate.max_novel_views))
        seat_metrics, warning = score_seats(avatar, renderer, dataset, cfg.render)
        metrics.update(seat_metrics)
        metrics.update(refined_scores(avatar, dataset, cfg.evaluate))
        metrics.update(render_all(avatar, renderer, cfg.render, stages["render"]))
        print(headline(metrics, output_dir))
        if warning:
            print(warning)
        return metrics

    @staticmethod
    def preprocess(cfg, stage_dir: Path) -> "tuple[Path, Dict[str, float]]":
        """The dataset directory (``data.dataset_dir``, else the stage's ``dataset``, or the
        ``data.cache_dir`` entry, reused when it exists) and the ``preprocess_*`` metrics."""
        preprocess = registry.build("task", {"name": "preprocess"})
        metrics: Dict[str, float] = {}

        def build(dataset_dir: Path) -> None:
            metrics.update({f"preprocess_{k}": v for k, v in
                            preprocess.write(cfg, dataset_dir, stage_dir).items()})

        cache_dir = cfg.data.get("cache_dir")
        if not cache_dir:
            dataset_dir = Path(cfg.data.dataset_dir or stage_dir / "dataset")
            build(dataset_dir)
            return dataset_dir, metrics
        from framework.data.cache import cached_dataset, dataset_key

        key = dataset_key(cfg.data, cfg.get("pose"), preprocess.cfg)
        dataset_dir, hit = cached_dataset(Path(cache_dir), key, build)
        metrics["preprocess_cache_hit"] = float(hit)
        if hit:
            print(f"preprocess: reusing {dataset_dir} (data.cache_dir)")
        return dataset_dir, metrics

