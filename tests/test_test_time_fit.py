"""NeRF-W's test-time protocol (framework/inference/test_time_fit.py): the fit reads only the
left half of a held-out frame, the score only the right half."""

import math

import torch

from framework.core.config import EvaluateConfig
from framework.inference import test_time_fit as ttf
from framework.rendering.avatar import load_avatar
from framework.training.trainer import Trainer
from tests.sphere_dataset import make_cfg


def test_the_fit_never_sees_the_pixels_it_is_scored_on(sphere, tmp_path, monkeypatch):
    cfg = make_cfg(sphere, tmp_path, "train.steps=2", "refiner=full", "refiner.start_step=0")
    Trainer(cfg, sphere, tmp_path, "cpu").run()
    avatar = load_avatar(tmp_path / "checkpoint.pt")
    assert avatar.refiner == "full"
    width = sphere.image_size[1]
    seen = []
    real = ttf.pixel_rays

    def spy(K, c2h, H, W, pixels=None, aabb=None):
        seen.append(pixels[:, 0].clone())
        return real(K, c2h, H, W, pixels=pixels, aabb=aabb)

    monkeypatch.setattr(ttf, "pixel_rays", spy)
    scores = ttf.test_time_fit(avatar, sphere, 3, EvaluateConfig().test_time_fit_refiner)
    assert len(seen) == 3 * len(sphere.ids("val"))
    assert all(int(cols.max()) < width // 2 for cols in seen)
    for key in ("psnr_ttf_val", "psnr_right_val", "ssim_ttf_val"):
        assert math.isfinite(scores[key]), key
    # the held-out frame's right half is the same pixels in both scores
    assert abs(scores["psnr_ttf_val"] - scores["psnr_right_val"]) < 20


def test_an_avatar_without_refinement_gets_no_test_time_fit(sphere, tmp_path):
    from framework.inference.test_time_fit import refined_scores

    cfg = make_cfg(sphere, tmp_path, "train.steps=1")
    Trainer(cfg, sphere, tmp_path, "cpu").run()
    avatar = load_avatar(tmp_path / "checkpoint.pt")
    assert avatar.refiner == "none"
    assert refined_scores(avatar, sphere, EvaluateConfig(test_time_fit_steps=5)) == {}
    assert torch.is_tensor(avatar.expression_mean)
