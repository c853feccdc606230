"""Frames the field should not learn: the quality signals on known inputs, and a real clip with
an opaque occluder pasted over the face in some frames (skipped without ../shared/data)."""

import numpy as np
import pytest
import torch

from framework.data.quality import (FIT_FLOOR_PX, FaceUnwrap, Limits, appearance_change,
                                    exclusion, frame_quality, outside_mask)
from tests.conftest import shared_file


def _face(n=40, seed=0):
    """A ring of landmark points with a few inside: a face-sized blob at (60, 50)."""
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.stack([60 + 25 * np.cos(angle), 50 + 30 * np.sin(angle)], 1)
    return np.concatenate([ring, ring.mean(0) + rng.uniform(-12, 12, (8, 2))])


def _texture_image(shift=(0.0, 0.0), h=100, w=120):
    ys, xs = np.mgrid[0:h, 0:w]
    xs, ys = xs - shift[0], ys - shift[1]
    return np.stack([xs * 2 % 256, ys * 2 % 256, (xs + ys) % 256], -1).astype(np.uint8)


def test_unwrap_follows_the_landmarks():
    """The same face translated by (7, 3) px unwraps to the same texture."""
    lm = _face()
    unwrap = FaceUnwrap(lm)
    a, visible_a, counted_a = unwrap(_texture_image(), lm)
    b, visible_b, counted_b = unwrap(_texture_image((7.0, 3.0)), lm + [7.0, 3.0])
    assert a.shape == (len(unwrap.texel_triangle), 3) and visible_a.all() and counted_a.all()
    assert visible_b.all() and counted_b.all()
    assert np.abs(a.astype(int) - b.astype(int)).max() <= 1


def test_unwrap_leaves_out_foreshortened_triangles_and_marks_texels_outside_the_image():
    lm = _face()
    unwrap = FaceUnwrap(lm)
    squashed = lm.copy()
    left = squashed[:, 0] < 60
    squashed[left, 0] = 60 - (60 - squashed[left, 0]) * 0.2  # the left half turned away
    _, visible, counted = unwrap(_texture_image(), squashed)
    assert visible.all() and 0.2 < counted.mean() < 0.8
    _, visible, _ = unwrap(_texture_image(), lm + [60.0, 0.0])  # half beyond the right edge
    assert 0.2 < visible.mean() < 0.8


def test_appearance_change_finds_a_block_over_the_face_despite_exposure_drift():
    lm = _face()
    unwrap = FaceUnwrap(lm)
    frames, blocked = [], {3, 7}
    for f in range(12):
        image = _texture_image((f * 0.5, 0.0)).astype(np.float32) * (0.9 + 0.02 * f)
        image = np.clip(image, 0, 255).astype(np.uint8)
        if f in blocked:
            image[45:90, 30:95] = 128  # covers the lower half of the face
        frames.append(unwrap(image, lm + [f * 0.5, 0.0]))
    share = appearance_change(*(np.stack(x) for x in zip(*frames)))
    clean = [share[f] for f in range(12) if f not in blocked]
    assert min(share[f] for f in blocked) > Limits.appearance_change
    assert max(clean) < 0.1


def test_outside_mask_is_the_share_of_the_hull_left_out():
    lm = np.array([[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]])
    mask = np.zeros((64, 64), np.uint8)
    mask[:, :30] = 255  # the left half of the 40x40 square
    assert outside_mask(lm, mask) == pytest.approx(0.5, abs=0.03)
    assert outside_mask(lm, np.full((64, 64), 255, np.uint8)) == 0.0


def test_fit_ratio_is_against_the_clip_median_with_a_floor():
    rows = frame_quality(np.zeros(5), np.zeros(5), np.zeros(5),
                         np.array([1.0, 1.1, 0.9, 1.0, 3.0]))
    assert [r["fit_ratio"] for r in rows] == pytest.approx([1.0, 1.1, 0.9, 1.0, 3.0])
    assert exclusion(rows[4], Limits()).startswith("poor pose fit: 3.0x")
    assert exclusion(rows[0], Limits()) is None
    tiny = frame_quality(np.zeros(3), np.zeros(3), np.zeros(3), np.array([0.01, 0.02, 0.6]))
    assert tiny[2]["fit_ratio"] == pytest.approx(0.6 / FIT_FLOOR_PX)  # sub-pixel: not poor
    assert exclusion(tiny[2], Limits()) is None


def test_exclusion_names_every_limit_exceeded():
    reason = exclusion({"appearance_change": 0.4, "region_change": 0.5, "region_ratio": 2.0,
                        "outside_mask": 0.3, "fit_rms_px": 2.0, "fit_ratio": 1.0}, Limits())
    assert reason == "occluded: 40% of the face unlike the clip; face outside the mask: 30%"
    region = {"appearance_change": 0.1, "region_change": 0.5, "region_ratio": 2.0,
              "outside_mask": 0.0, "fit_rms_px": 1.0, "fit_ratio": 1.0}
    assert exclusion(region, Limits()).startswith("occluded: 50% of an eye")
    # the same share in a clip where every region changes that much is the clip, not a hand
    assert exclusion({**region, "region_ratio": 0.4}, Limits()) is None


# ------------------------------------------------------------------ the pasted-occluder clip

#: frame ranges of the shared clip (72 frames) that get an occluder, and which one; 65..71 are
#: the held-out tenth, so 66..68 test that scoring skips them.
OCCLUDERS = {range(20, 30): "grey block", range(50, 58): "hand", range(66, 69): "eyes"}


def _paste(image, landmarks, kind):
    """An opaque occluder over the face, placed by the clean frame's landmarks."""
    import cv2

    out = image.copy()
    (x0, y0), (x1, y1) = landmarks.min(0), landmarks.max(0)
    w, h = x1 - x0, y1 - y0
    if kind == "grey block":  # nose, mouth and chin
        cv2.rectangle(out, (int(x0 - 0.05 * w), int(y0 + 0.45 * h)),
                      (int(x1 + 0.05 * w), int(y1 + 0.1 * h)), (128, 128, 128), -1)
    elif kind == "hand":  # a skin-coloured blob across the lower face
        cv2.ellipse(out, (int((x0 + x1) / 2), int(y0 + 0.7 * h)), (int(0.55 * w), int(0.3 * h)),
                    -15, 0, 360, (224, 172, 140), -1)
    else:  # a dark band over the eyes
        cv2.rectangle(out, (int(x0 - 0.05 * w), int(y0 + 0.15 * h)),
                      (int(x1 + 0.05 * w), int(y0 + 0.5 * h)), (60, 50, 40), -1)
    return out


@pytest.fixture(scope="module")
def occluded_clip(tmp_path_factory):
    """single_face.mp4 with the occluders pasted in, written with OpenCV; the occluded ids."""
    import cv2

    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.data.video import read_frames

    frames = read_frames(shared_file("single_face.mp4"))
    landmarker = MediaPipeLandmarks(blendshapes=False)
    path = tmp_path_factory.mktemp("clip") / "occluded.mp4"
    h, w = frames[0].image.shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (w, h))
    occluded = set()
    for frame in frames:
        image = frame.image
        kind = next((k for r, k in OCCLUDERS.items() if frame.index in r), None)
        if kind is not None:
            image = _paste(image, landmarker.detect(image).points_2d, kind)
            occluded.add(frame.index)
        else:
            landmarker.detect(image)  # keep the tracker in video order
        writer.write(np.ascontiguousarray(image[..., ::-1]))
    writer.release()
    return path, occluded, len(frames)


@pytest.mark.slow
def test_every_occluded_frame_is_flagged_and_none_is_learnt(occluded_clip, tmp_path):
    import cv2

    from framework.data.dataset import Dataset
    from framework.training.trainer import RayBatcher
    from tests.test_preprocess import _run

    path, occluded, n = occluded_clip
    metrics = _run(tmp_path, {"name": "video", "source": str(path), "progress": False,
                              "image_size": 64},
                   pose={"name": "threedmm", "iterations": 30})
    ds = Dataset.load(tmp_path / "dataset")
    excluded = ds.excluded()
    flagged = set(excluded) | set(ds.skipped_frames)
    assert occluded <= flagged, f"not flagged: {sorted(occluded - flagged)}"
    assert all(excluded[i].startswith("occluded") for i in occluded & set(excluded))
    false_positives = sorted(flagged - occluded)
    assert len(false_positives) <= 1, excluded  # measured: 0 of the 51 clean frames
    assert metrics["excluded_frames"] == len(excluded)

    # the held-out tenth is still the clip's last frames; its occluded frames are not scored
    n_val = int(np.floor(n * 0.1 + 0.5))
    stored_val = [f["id"] for f in ds.meta["frames"] if f["split"] == "val"]
    assert stored_val == list(range(n - n_val, n))
    assert set(ds.excluded("val")) == occluded & set(stored_val) == {66, 67, 68}
    assert not set(ds.ids("val")) & occluded

    # training draws rays only from the frames that are left
    train = ds.tensors("train")
    assert not set(ds.ids("train")) & occluded
    batcher = RayBatcher(train, torch.zeros(len(train["images"]), ds.expression_dim),
                         torch.from_numpy(ds.scene_aabb), torch.zeros(3), 0.75, 0, seed=0)
    from plugins.refiners.per_frame import NoRefiner

    no_refiner = NoRefiner(NoRefiner.Config(), len(train["images"]), ds.expression_dim)
    origins = batcher.sample(4096, no_refiner).rays.origins.double()  # at its frame's camera
    all_ids, all_cams = ds.ids(), torch.from_numpy(ds.cameras()[:, :3, 3]).double()
    same = torch.cdist(origins, all_cams) < 1e-6
    assert same.any(1).all()
    assert not {int(all_ids[j]) for j in torch.nonzero(same)[:, 1]} & occluded

    # the contact sheet shows the exclusions in red
    sheet = cv2.imread(str(tmp_path / "contact_sheet.png"))[..., ::-1].astype(int)
    red = (sheet[..., 0] > 240) & (sheet[..., 1] < 30) & (sheet[..., 2] < 30)  # pure red
    assert red.sum() > 500


def _paste_small(image, landmarks, kind):
    """A skin-coloured blob over the mouth, one eye or the chin alone (MediaPipe indices:
    13 upper lip, 159 an upper eyelid, 152 the chin)."""
    import cv2

    out = image.copy()
    (x0, y0), (x1, y1) = landmarks.min(0), landmarks.max(0)
    w, h = x1 - x0, y1 - y0
    centre, axes = {"mouth": (landmarks[13], (0.22, 0.12)), "eye": (landmarks[159], (0.14, 0.09)),
                    "chin": (landmarks[152] - [0, 0.06 * h], (0.2, 0.1))}[kind]
    cv2.ellipse(out, (int(centre[0]), int(centre[1])), (int(axes[0] * w), int(axes[1] * h)),
                0, 0, 360, (224, 172, 140), -1)
    return out


@pytest.mark.parametrize("clip", ["single_face.mp4", "carphone.mp4"])
def test_a_hand_over_the_mouth_an_eye_or_the_chin_alone_is_flagged(clip):
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.data.quality import FaceUnwrap, face_changes
    from framework.data.video import read_frames

    landmarker = MediaPipeLandmarks(blendshapes=False)
    images, points = [], []
    for frame in read_frames(shared_file(clip)):
        found = landmarker.detect(frame.image)
        if found is not None:
            images.append(frame.image)
            points.append(found.points_2d)
    kinds = {i: ("mouth", "eye", "chin")[k % 3] for k, i in enumerate(range(10, len(images), 12))}
    for i, kind in kinds.items():
        images[i] = _paste_small(images[i], points[i], kind)
    unwrap = FaceUnwrap(np.median(np.stack(points), axis=0))
    stacked = [np.stack(x) for x in zip(*(unwrap(im, p) for im, p in zip(images, points)))]
    whole, regions = face_changes(*stacked, unwrap.texel_cell)
    zeros = np.zeros(len(images))
    flagged = {i for i, q in enumerate(frame_quality(whole, regions, zeros, zeros + 1.0))
               if exclusion(q, Limits())}
    assert (whole[sorted(kinds)] < Limits().appearance_change).all()  # the face cannot tell
    assert flagged == set(kinds), (sorted(flagged), regions[sorted(kinds)])
