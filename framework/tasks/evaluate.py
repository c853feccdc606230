"""``task=evaluate``: PSNR/SSIM/L1 on held-out frames (and novel views), ms per frame, memory."""

from framework.config import device_of
from framework.contracts import Task
from framework.errors import ConfigError
from framework.registry import register


@register("task", "evaluate")
class EvaluateTask(Task):
    """Evaluate ``evaluate.checkpoint`` on its dataset's held-out frames and novel views."""

    def run(self, cfg, output_dir):
        from framework.avatar import load_avatar
        from framework.data.dataset import Dataset
        from framework.evaluation import evaluate
        from framework.export import use_backend

        opts = cfg.evaluate
        if not opts.checkpoint:
            raise ConfigError("task=evaluate needs evaluate.checkpoint=<checkpoint.pt>")
        avatar = load_avatar(opts.checkpoint, device_of(cfg))
        use_backend(avatar, cfg.backend, cfg.onnx_model)
        dataset = Dataset.load(opts.dataset or avatar.dataset)
        return evaluate(avatar, dataset, output_dir, opts.max_frames, opts.max_novel_views,
                        opts.chunk)
