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
- ``psnr_face_val``, ``psnr_hair_val``, ``psnr_border_val``, ``psnr_background_val``: where the
  error is -- inside the convex hull of the frame's landmarks, the rest of the mask (hair,
  ears, neck), within 2 px of the mask's edge, and outside it
  (``framework/inference/evaluation.py`` ``region_map``; ``evaluate/error_regions.png`` shows
  the first held-out frame's error beside its regions);
- ``frames_val``: held-out frames evaluated; ``frames_val_excluded``: held-out frames skipped
  because preprocessing excluded them (occluded face or poor pose fit,
  ``framework/data/quality.py``);
- ``psnr_novel``, ``ssim_novel``, ``psnr_masked_novel``, ``ssim_masked_novel``, ``l1_novel``,
  ``views_novel``: the same on the ground-truth novel views from the round table's other seats
  (synthetic data only; ``evaluate.max_novel_views``; views of excluded frames are skipped);
- ``ms_per_frame`` (median, after one untimed render), ``samples_per_ray``, ``peak_memory_mb``;
- with refinement (``refiner=`` in training): ``psnr_ttf_val`` (and ``ssim_``, masked, ``l1_``)
  after the test-time fit of each held-out frame's camera, code and colour on its left half,
  scored on its right half; ``psnr_right_val`` etc. the same half without the fit
  (``evaluate.test_time_fit_steps``);
- the seats (``framework/inference/seat_scores.py``, the table of ``render.*``):
  ``coverage_yaw_deg`` (and ``coverage_yaw_min_deg`` / ``_max_deg``, pitch likewise): the head
  yaw range of the train cameras; ``seat_<k>_yaw_deg``; ``seats_extrapolated``: seats beyond
  the covered range (a warning names them); ``seat_<k>_depth_error_mm`` and
  ``seat_depth_error_mm_max``: the median |rendered - face-model depth| at the landmarks each
  seat sees.

Held out by angle instead of by time: preprocess with ``data.held_out=yaw`` (the most turned
frames to one side are held out); ``psnr_val`` then scores them.
"""

from framework.core.contracts import Task
from framework.core.errors import InputError
from framework.core.registry import register


@register("task", "evaluate")
class EvaluateTask(Task):
    """Evaluate ``avatar`` on its dataset's held-out frames and novel views."""

    def run(self, cfg, output_dir):
        from framework.data.dataset import Dataset
        from framework.inference.loading import avatar_path, load_for_inference
        from framework.inference.scorecard import scorecard

        opts = cfg.evaluate
        avatar, renderer = load_for_inference(avatar_path(cfg), cfg)
        dataset = Dataset.load(opts.dataset) if opts.dataset else avatar.training_dataset()
        codes = avatar.expression_mean.numel()
        if dataset.expression_dim != codes:
            raise InputError(f"checkpoint {avatar.path} takes {codes}-value expression codes; "
                             f"dataset {dataset.root} has {dataset.expression_dim}-value ones "
                             "(another face model): evaluate it on its own kind of dataset")
        metrics, warning = scorecard(avatar, renderer, dataset, output_dir, cfg)
        if warning:
            print(f"evaluate: {warning}")
        return metrics

