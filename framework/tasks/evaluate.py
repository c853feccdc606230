"""``task=evaluate``: PSNR/SSIM/L1 on held-out frames (and novel views), ms per frame, memory."""

from framework.core.contracts import Task
from framework.core.errors import InputError
from framework.core.registry import register


@register("task", "evaluate")
class EvaluateTask(Task):
    """Evaluate ``evaluate.checkpoint`` on its dataset's held-out frames and novel views."""

    def run(self, cfg, output_dir):
        from framework.inference.avatar import checkpoint_of, load_for_inference
        from framework.data.dataset import Dataset
        from framework.inference.evaluation import evaluate

        opts = cfg.evaluate
        avatar = load_for_inference(checkpoint_of(cfg, "evaluate"), cfg)
        dataset = Dataset.load(opts.dataset or avatar.dataset)
        codes = avatar.expression_mean.numel()
        if dataset.expression_dim != codes:
            raise InputError(f"checkpoint {avatar.path} takes {codes}-value expression codes; "
                             f"dataset {dataset.root} has {dataset.expression_dim}-value ones "
                             "(another face model): evaluate it on its own kind of dataset")
        return evaluate(avatar, dataset, output_dir, opts.max_frames, opts.max_novel_views,
                        opts.chunk)
