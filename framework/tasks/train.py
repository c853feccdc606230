"""``task=train``: fit an avatar to a dataset written by ``task=preprocess``."""

from framework.core.config import device_of
from framework.core.contracts import Task
from framework.core.registry import register


@register("task", "train")
class TrainTask(Task):
    """Train the configured graph on ``train.dataset``; checkpoint, preview and metrics."""

    def check(self, cfg, output_dir):
        from framework.training.trainer import check_training

        check_training(cfg, output_dir)

    def run(self, cfg, output_dir):
        from framework.training.trainer import Trainer, load_dataset

        trainer = Trainer(cfg, load_dataset(cfg.train.dataset), output_dir, device_of(cfg))
        metrics = trainer.run()
        print(f"checkpoint: {trainer.ckpt_path}")
        return metrics
