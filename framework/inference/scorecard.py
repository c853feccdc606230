"""Every score of a trained avatar on its dataset, in one call: the held-out frames and novel
views (framework/inference/evaluation.py), the seats (seat_scores.py) and, for an avatar
trained with a refiner, the test-time fit (test_time_fit.py). ``task=evaluate`` and the main
job both report exactly this, so their metric keys cannot drift apart."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Tuple

from framework.data.dataset import Dataset
from framework.inference.evaluation import evaluate
from framework.inference.seat_scores import score_seats
from framework.inference.test_time_fit import refined_scores
from framework.rendering.avatar import Avatar
from framework.rendering.renderer import Renderer


def scorecard(avatar: Avatar, renderer: Renderer, dataset: Dataset, output_dir: Path,
              cfg) -> Tuple[Dict[str, float], str]:
    """``(metrics, coverage warning or '')`` with ``evaluate.*`` and the table of ``render.*``."""
    opts = cfg.evaluate
    metrics = evaluate(avatar, renderer, dataset, Path(output_dir), opts.max_frames,
                       opts.max_novel_views)
    seat_metrics, warning = score_seats(avatar, renderer, dataset, cfg.render)
    return {**metrics, **seat_metrics, **refined_scores(avatar, dataset, opts)}, warning
