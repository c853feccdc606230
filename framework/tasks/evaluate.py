"""``task=evaluate``: PSNR/SSIM/L1 on held-out frames (and novel views), ms per frame, memory."""

from framework.core.contracts import Task
from framework.core.registry import register


@register("task", "evaluate")
class EvaluateTask(Task):
    """Evaluate ``evaluate.checkpoint`` on its dataset's held-out frames and novel views."""

    def run(self, cfg, output_dir):
        from framework.inference.avatar import checkpoint_of, load_for_inference
        from framework.data.dataset import Dataset
        from framework.inference.evaluation import evaluate

        opts = cfg.evaluate
        avatar, renderer = load_for_inference(checkpoint_of(cfg, "evaluate"), cfg)
        dataset = Dataset.load(opts.dataset or avatar.dataset)
        return evaluate(avatar, renderer, dataset, output_dir, opts.max_frames,
                        opts.max_novel_views)
