"""``task=evaluate``: PSNR/SSIM/L1 on held-out frames (and novel views), ms per frame, memory.

The protocol is self-reenactment as INSTA and FlashAvatar use it: the held-out frames are the
last ``data.val_fraction`` (10%) of the clip, consecutive (``held_out_split``), each rendered
with its own camera and expression code and compared with its photo composited onto the render
background with its mask. ``evaluate.max_frames`` (0: all) scores the first N of them; frames
excluded by preprocessing are not scored.

Metric keys (``metrics.json``; the main job returns the same keys):

- ``psnr_val``, ``ssim_val``: whole crop, every pixel counts (background included), mean over
  the evaluated held-out frames;
- ``psnr_masked_val``, ``ssim_masked_val``: only the mask's pixels count;
- ``l1_val``: mean absolute error inside the mask;
- ``frames_val``: held-out frames evaluated; ``frames_val_excluded``: held-out frames skipped
  because preprocessing excluded them (occluded face or poor pose fit,
  ``framework/data/quality.py``);
- ``psnr_novel``, ``ssim_novel``, ``psnr_masked_novel``, ``ssim_masked_novel``, ``l1_novel``,
  ``views_novel``: the same on the ground-truth novel views from the round table's other seats
  (synthetic data only; ``evaluate.max_novel_views``; views of excluded frames are skipped);
- ``ms_per_frame`` (median, after one untimed render), ``samples_per_ray``, ``peak_memory_mb``.
"""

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
        avatar, renderer = load_for_inference(checkpoint_of(cfg, "evaluate"), cfg)
        dataset = Dataset.load(opts.dataset) if opts.dataset else avatar.training_dataset()
        codes = avatar.expression_mean.numel()
        if dataset.expression_dim != codes:
            raise InputError(f"checkpoint {avatar.path} takes {codes}-value expression codes; "
                             f"dataset {dataset.root} has {dataset.expression_dim}-value ones "
                             "(another face model): evaluate it on its own kind of dataset")
        return evaluate(avatar, renderer, dataset, output_dir, opts.max_frames,
                        opts.max_novel_views)
