"""Image metrics against analytic values: whole crop and masked PSNR/SSIM."""

import math

import pytest
import torch

from framework.inference.evaluation import image_metrics

H, W = 32, 40


def _grey(value=0.5):
    return torch.full((H, W, 3), value)


def _box_mask():
    mask = torch.zeros(H, W)
    mask[8:24, 10:30] = 1.0  # 320 of 1280 pixels: a quarter
    return mask


def test_identical_images_score_the_ceiling_and_ssim_one():
    truth = torch.rand(H, W, 3, generator=torch.Generator().manual_seed(0))
    m = image_metrics(truth.clone(), truth, _box_mask())
    assert m["psnr"] == m["psnr_masked"] == pytest.approx(120.0)  # MSE floored at 1e-12
    assert m["ssim"] == pytest.approx(1.0, abs=1e-5)
    assert m["ssim_masked"] == pytest.approx(1.0, abs=1e-5)
    assert m["l1"] == 0.0


def test_known_noise_gives_the_known_psnr():
    """+-0.1 with random signs everywhere: MSE 0.01 exactly, so 20 dB on the crop and inside
    any mask."""
    signs = torch.randint(0, 2, (H, W, 3), generator=torch.Generator().manual_seed(1)) * 2 - 1
    m = image_metrics(_grey() + 0.1 * signs, _grey(), _box_mask())
    assert m["psnr"] == pytest.approx(20.0, abs=1e-4)
    assert m["psnr_masked"] == pytest.approx(20.0, abs=1e-4)
    assert m["l1"] == pytest.approx(0.1, abs=1e-6)
    assert m["ssim"] < 0.5


def test_error_inside_the_mask_only_counts_fully_in_the_masked_score():
    """An error of 0.1 on the mask's quarter of the crop: 20 dB masked, and the whole-crop MSE
    is a quarter of it, 20 + 10 log10(4) dB; the SSIM over the mask is the lower one."""
    mask = _box_mask()
    render = _grey() + 0.1 * mask[..., None] * torch.tensor([1.0, -1.0, 1.0])
    m = image_metrics(render, _grey(), mask)
    assert m["psnr_masked"] == pytest.approx(20.0, abs=1e-4)
    assert m["psnr"] == pytest.approx(20.0 + 10 * math.log10(4.0), abs=1e-4)
    assert m["ssim_masked"] < m["ssim"] < 1.0


def test_an_empty_mask_has_no_masked_score():
    m = image_metrics(_grey(0.4), _grey(), torch.zeros(H, W))
    assert math.isnan(m["psnr_masked"]) and math.isnan(m["ssim_masked"])
    assert m["psnr"] == pytest.approx(20.0, abs=1e-4)


def test_region_map_splits_face_hair_border_and_background():
    import numpy as np

    from framework.inference.evaluation import region_map, region_metrics

    mask = torch.zeros(20, 20)
    mask[4:16, 4:16] = 1
    landmarks = np.array([[8.0, 8.0], [12.0, 8.0], [12.0, 12.0], [8.0, 12.0]])
    labels = region_map(mask, landmarks)
    assert labels[10, 10] == 1 and labels[6, 13] == 2  # inside the hull / the rest of the mask
    assert labels[4, 10] == 3 and labels[15, 10] == 3 and labels[2, 10] == 3  # the edge band
    assert labels[0, 0] == 4
    truth = torch.zeros(20, 20, 3)
    render = truth.clone()
    render[labels == 2] = 0.1  # an error on the hair alone
    scores = region_metrics(render, truth, labels)
    assert scores["psnr_hair"] == pytest.approx(20.0, abs=1e-4)
    assert scores["psnr_face"] > 100 and scores["psnr_background"] > 100
