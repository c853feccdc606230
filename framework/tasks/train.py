"""``task=train``: fit an avatar to a dataset written by ``task=preprocess``."""

from framework.config import device_of
from framework.contracts import Task
from framework.registry import register


@register("task", "train")
class TrainTask(Task):
    """Train the configured graph on ``train.dataset``; checkpoint, preview and metrics."""

    def run(self, cfg, output_dir):
        from framework.training import Trainer, load_dataset

        trainer = Trainer(cfg, load_dataset(cfg.train.dataset), output_dir, device_of(cfg))
        metrics = trainer.run()
        print(f"checkpoint: {trainer.ckpt_path}")
        return metrics
