"""Crops keep intrinsics exact; crop sampling matches the pixel convention; masks."""

from pathlib import Path

import numpy as np
import pytest

from framework.data.crop import CropBox, crop_boxes, crop_image, crop_intrinsics_for
from framework.data.masks import SelfieSegmenter, hull_mask, mask_iou
from framework.core.errors import ConfigError, InputError
from framework.geometry.cameras import intrinsics_from_fov, project_points
from framework.geometry.rigid import make_rigid

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_crop_keeps_intrinsics_exact():
    """Project with the crop's K == map the frame's projections through the box."""
    rng = np.random.default_rng(0)
    K = intrinsics_from_fov(55.0, 640, 360)
    T = make_rigid(np.eye(3), [0.02, -0.01, 0.6])
    pts = rng.uniform(-0.1, 0.1, (50, 3))
    uv, _ = project_points(K, T, pts)
    for box, size in ((CropBox(211.3, 40.7, 301.9), 224), (CropBox(-20.0, -35.5, 500.0), 64)):
        K_crop = crop_intrinsics_for(K, box, size)
        uv_crop, _ = project_points(K_crop, T, pts)
        np.testing.assert_allclose(uv_crop, box.to_crop(uv, size), atol=1e-9)


def test_crop_sampling_follows_the_pixel_convention():
    """On a linear ramp (exact under bilinear sampling), crop pixel i holds the ramp's value at
    the source coordinate that ``CropBox.to_crop`` maps to i + 0.5: image and K agree."""
    h, w = 120, 160
    ys, xs = np.mgrid[0:h, 0:w] + 0.5  # pixel centres, continuous coords
    ramp = (0.3 * xs + 0.7 * ys).astype(np.float32)
    box = CropBox(30.25, 20.5, 48.0)  # upsampling, interior
    size = 64
    crop = crop_image(ramp, box, size)
    jj, ii = np.mgrid[0:size, 0:size] + 0.5
    src_x = box.x0 + ii * box.side / size
    src_y = box.y0 + jj * box.side / size
    np.testing.assert_allclose(crop, 0.3 * src_x + 0.7 * src_y, atol=1e-3)
    down = crop_image(ramp, CropBox(10.0, 10.0, 96.0), 24)  # downsampling (blurred) keeps a ramp
    jj, ii = np.mgrid[0:24, 0:24] + 0.5
    expect = 0.3 * (10 + ii * 4) + 0.7 * (10 + jj * 4)
    np.testing.assert_allclose(down[2:-2, 2:-2], expect[2:-2, 2:-2], atol=0.05)
    mask = np.zeros((h, w), np.uint8)
    mask[40:80, 50:100] = 255
    assert set(np.unique(crop_image(mask, box, size, nearest=True))) <= {0, 255}


def test_crop_boxes_are_stable_and_contain_the_face():
    rng = np.random.default_rng(1)
    base = rng.uniform([200, 100], [300, 220], (68, 2))
    F = 40
    drift = np.stack([np.linspace(0, 30, F), np.zeros(F)], 1)[:, None]
    jitter = rng.normal(0, 2.0, (F, 1, 2))
    lm = base[None] + drift + jitter
    boxes = crop_boxes(lm, scale=1.9, smooth_sigma=3.0)
    sides = np.array([b.side for b in boxes])
    np.testing.assert_allclose(sides, sides[0])  # fixed side: one scale for the clip
    centres = np.array([[b.x0 + b.side / 2, b.y0 + b.side / 2] for b in boxes])
    raw = (lm.min(1) + lm.max(1)) / 2
    assert np.diff(centres[:, 0], 2).std() < 0.5 * np.diff(raw[:, 0], 2).std()  # smoother
    for b, p in zip(boxes, lm):
        inside = (p >= [b.x0, b.y0]) & (p <= [b.x0 + b.side, b.y0 + b.side])
        assert inside.all()
    free = crop_boxes(lm * np.linspace(0.8, 1.2, F)[:, None, None], fixed_side=False, smooth_sigma=0)
    assert not np.allclose([b.side for b in free], free[0].side)
    with pytest.raises(InputError, match="finite landmarks"):
        crop_boxes(np.full((2, 5, 2), np.nan))
    with pytest.raises(ConfigError, match="scale"):
        crop_boxes(lm, scale=0)


def test_hull_mask_covers_face_hair_and_neck():
    rng = np.random.default_rng(2)
    t = rng.uniform(0, 2 * np.pi, 200)
    r = np.sqrt(rng.uniform(0, 1, 200))
    lm = np.stack([160 + 40 * r * np.cos(t), 120 + 55 * r * np.sin(t)], 1)  # face ellipse
    plain = hull_mask(lm, (240, 320), hair=0.0, neck=0.0, grow=0.0)
    full = hull_mask(lm, (240, 320))
    px = np.floor(lm).astype(int)
    assert (full[px[:, 1], px[:, 0]] == 255).all()
    assert full.sum() > plain.sum()
    top, bottom = lm[:, 1].min(), lm[:, 1].max()
    assert full[int(top) - 30, 160] == 255 and plain[int(top) - 30, 160] == 0  # hair
    assert full[int(bottom) + 20, 160] == 255 and plain[int(bottom) + 20, 160] == 0  # neck
    assert full[5, 5] == 0 and full[120, 315] == 0
    tilted = hull_mask(lm, (240, 320), up=(1.0, 0.0), neck=0.0, grow=0.0)  # head lying right
    assert tilted[120, int(lm[:, 0].max()) + 15] == 255
    assert mask_iou(full, full) == 1.0 and 0 < mask_iou(full, plain) < 1
    with pytest.raises(InputError, match="landmarks"):
        hull_mask(np.zeros((2, 2)), (10, 10))
    with pytest.raises(ConfigError, match="hair"):
        hull_mask(lm, (240, 320), hair=-1)


def test_segmenter_errors(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        SelfieSegmenter(tmp_path / "none.tflite")
    (tmp_path / "bad.tflite").write_bytes(b"not a model")
    with pytest.raises(InputError, match="not a loadable"):
        SelfieSegmenter(tmp_path / "bad.tflite")
    with pytest.raises(ConfigError, match="threshold"):
        SelfieSegmenter(tmp_path / "bad.tflite", threshold=1.5)


@pytest.mark.skipif(not (DATA / "selfie_segmentation.tflite").exists(),
                    reason=f"segmentation model not found in {DATA}")
def test_selfie_segmentation_on_real_frame():
    from framework.data.video import read_frames

    frame = read_frames(DATA / "single_face.mp4", max_frames=1)[0].image
    seg = SelfieSegmenter(DATA / "selfie_segmentation.tflite")
    mask = seg(frame)
    assert mask.shape == frame.shape[:2] and set(np.unique(mask)) <= {0, 255}
    assert mask[200, 300] == 255  # the face (centre of the detected face box)
    assert mask[20, 20] == 0 and mask[20, 620] == 0  # the door and the wall behind
    assert 0.1 < (mask > 0).mean() < 0.7
    with pytest.raises(InputError, match="RGB uint8"):
        seg(frame.astype(np.float32))
