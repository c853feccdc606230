"""The dataset format: round trip, atomic writes, validation, clear errors on damage."""

import json
import warnings

import numpy as np
import pytest
import torch

from framework.data.dataset import (Dataset, FrameRecord, NovelViewRecord, held_out_split,
                                    write_dataset)
from framework.core.errors import ConfigError, InputError
from framework.geometry.cameras import intrinsics_from_fov, look_at

H, W, C, L = 16, 20, 3, 5
BOX = [-0.2, -0.2, -0.2, 0.2, 0.3, 0.2]


def _frames(n=6, val_fraction=0.34, seed=0):
    rng = np.random.default_rng(seed)
    K = intrinsics_from_fov(40.0, W, H)
    frames = []
    for i, split in enumerate(held_out_split(n, val_fraction)):
        frames.append(FrameRecord(
            id=10 + 2 * i, image=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            mask=rng.random((H, W)) > 0.5,
            camera_to_head=look_at(np.array([0.1 * i, 0.0, -0.6]), np.zeros(3)),
            intrinsics=K, expression=rng.normal(size=C), landmarks_2d=rng.random((L, 2)) * W,
            confidence=0.9, split=split, residual_before=0.002 * i, residual_after=0.001 * i))
    return frames


def _write(path, frames=None, **kw):
    frames = _frames() if frames is None else frames
    args = dict(scene_aabb=BOX, provenance={"source": "test", "config": {"a": 1}})
    args.update(kw)
    return write_dataset(path, frames, **args)


def test_round_trip_keeps_every_value(tmp_path):
    frames = _frames()
    view = NovelViewRecord(frame=frames[-1].id, seat=2, image=frames[0].image,
                           mask=frames[0].mask.astype(np.uint8) * 255,
                           camera_to_head=frames[1].camera_to_head, intrinsics=frames[0].intrinsics)
    model = tmp_path / "model.npz"
    np.savez(model, mean=np.zeros((L, 3)))
    _write(tmp_path / "ds", frames, novel_views=[view], face_model=model, skipped_frames=[11, 3],
           ground_truth={"expression_params": np.ones((6, 4))})
    ds = Dataset.load(tmp_path / "ds")
    assert len(ds) == 6 and ds.image_size == (H, W) and ds.expression_dim == C
    np.testing.assert_array_equal(ds.ids(), [f.id for f in frames])
    np.testing.assert_array_equal(ds.ids("val"), [f.id for f in frames if f.split == "val"])
    np.testing.assert_array_equal(np.round(ds.images() * 255), [f.image for f in frames])
    np.testing.assert_array_equal(ds.masks(), [f.mask for f in frames])
    np.testing.assert_allclose(ds.cameras(), [f.camera_to_head for f in frames], atol=1e-6)
    np.testing.assert_allclose(ds.intrinsics("train"), [frames[0].intrinsics] * 4, rtol=1e-6)
    np.testing.assert_allclose(ds.expressions(), [f.expression for f in frames], rtol=1e-6)
    np.testing.assert_allclose(ds.landmarks(), [f.landmarks_2d for f in frames], rtol=1e-6)
    before, after = ds.residuals()
    np.testing.assert_allclose(after, [f.residual_after for f in frames], rtol=1e-6)
    train = np.array([f.expression for f in frames if f.split == "train"])
    np.testing.assert_allclose(ds.expression_mean, train.mean(0), rtol=1e-6)
    np.testing.assert_allclose(ds.expression_std, train.std(0), rtol=1e-6)
    assert ds.skipped_frames == [3, 11]
    assert ds.face_model_path.read_bytes() == model.read_bytes()
    assert ds.ground_truth["expression_params"] == np.ones((6, 4)).tolist()
    assert ds.provenance["source"] == "test" and "created" in ds.provenance
    (got,) = ds.novel_views()
    np.testing.assert_array_equal(got.image, view.image)
    np.testing.assert_array_equal(got.mask, view.mask)
    assert (got.frame, got.seat) == (view.frame, view.seat)
    tensors = ds.tensors("train")
    assert tensors["images"].shape == (4, H, W, 3) and tensors["images"].dtype == torch.float32


@pytest.mark.parametrize("n,fraction,n_val", [(20, 0.15, 3), (1, 0.15, 0), (10, 0.0, 0),
                                              (3, 0.05, 1), (2, 0.9, 1), (100, 0.1, 10),
                                              (25, 0.1, 3), (24, 0.1, 2), (14, 0.1, 1),
                                              (5, 0.1, 1), (2, 0.1, 1), (1, 0.1, 0)])
def test_held_out_split_takes_the_last_frames(n, fraction, n_val):
    split = held_out_split(n, fraction)
    assert split == ["train"] * (n - n_val) + ["val"] * n_val


def test_held_out_split_is_the_last_tenth_by_default_for_every_clip_length():
    from framework.data.schema import DataConfig

    fraction = DataConfig(name="x").val_fraction
    assert fraction == 0.1
    for n in range(2, 400):
        split = held_out_split(n, fraction)
        n_val = split.count("val")
        assert split[n - n_val:] == ["val"] * n_val  # consecutive, at the end
        assert 1 <= n_val <= n - 1
        assert abs(n_val - n * fraction) <= 0.5 or n_val == 1  # nearest count, half up


def test_rewriting_replaces_a_dataset_and_leaves_no_temporaries(tmp_path):
    _write(tmp_path / "ds")
    _write(tmp_path / "ds", _frames(n=4, seed=3))
    assert len(Dataset.load(tmp_path / "ds")) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_a_failed_write_leaves_nothing_behind(tmp_path):
    frames = _frames()
    frames[3].expression = np.full(C, np.nan)
    with pytest.raises(InputError, match=r"frame 16\.expression contains NaN"):
        _write(tmp_path / "ds", frames)
    assert list(tmp_path.iterdir()) == []


def test_refuses_to_overwrite_a_directory_that_is_not_a_dataset(tmp_path):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "thesis.tex").write_text("precious")
    with pytest.raises(InputError, match="not a Roundtable dataset"):
        _write(tmp_path / "ds")
    assert (tmp_path / "ds" / "thesis.tex").read_text() == "precious"


@pytest.mark.parametrize("field,value,match", [
    ("camera_to_head", np.diag([1.0, 1.0, -1.0, 1.0]), "not a rigid transform"),
    ("intrinsics", np.eye(3) * -1, "not a pinhole matrix"),
    ("mask", np.full((H, W), 7, np.uint8), "0/255"),
    ("image", np.zeros((H, W + 1, 3), np.uint8), "image"),
    ("expression", np.zeros(C + 1), "expression"),
    ("split", "test", "split"),
    ("confidence", 1.5, "confidence"),
    ("quality", {"appearance_change": float("nan")}, "quality"),
    ("quality", [0.1], "quality"),
    ("excluded", "", "excluded"),
])
def test_writer_rejects_bad_frames_naming_the_field(tmp_path, field, value, match):
    frames = _frames()
    setattr(frames[2], field, value)
    with pytest.raises(InputError, match=match):
        _write(tmp_path / "ds", frames)


def test_writer_needs_a_train_frame_and_unique_ids(tmp_path):
    frames = _frames()
    for f in frames:
        f.split = "val"
    with pytest.raises(InputError, match="train split"):
        _write(tmp_path / "a", frames)
    frames = _frames()
    frames[1].id = frames[0].id
    with pytest.raises(InputError, match="unique"):
        _write(tmp_path / "b", frames)


def test_excluded_frames_are_in_no_split_but_stay_stored(tmp_path):
    frames = _frames(n=6)  # 4 train, 2 val
    frames[1].excluded, frames[5].excluded = "occluded: 40% of the face", "poor pose fit"
    frames[1].quality = {"appearance_change": 0.4, "fit_ratio": 1.0}
    ds = Dataset.load(_write(tmp_path / "ds", frames))
    assert len(ds) == 6 and len(ds.ids()) == 6
    np.testing.assert_array_equal(ds.ids("train"), [frames[i].id for i in (0, 2, 3)])
    np.testing.assert_array_equal(ds.ids("val"), [frames[4].id])
    assert ds.tensors("train")["images"].shape[0] == 3
    assert ds.excluded() == {frames[1].id: frames[1].excluded, frames[5].id: "poor pose fit"}
    assert ds.excluded("val") == {frames[5].id: "poor pose fit"}
    assert ds.meta["frames"][1]["quality"] == {"appearance_change": 0.4, "fit_ratio": 1.0}
    usable = np.array([frames[i].expression for i in (0, 2, 3)])
    np.testing.assert_allclose(ds.expression_mean, usable.mean(0), rtol=1e-6)


def test_writer_refuses_a_dataset_whose_train_frames_are_all_excluded(tmp_path):
    frames = _frames(n=6)
    for f in frames[:4]:
        f.excluded = "occluded"
    with pytest.raises(InputError, match="all 4 train frames are excluded"):
        _write(tmp_path / "ds", frames)


def _edit_json(path, edit):
    index = path / "dataset.json"
    meta = json.loads(index.read_text())
    edit(meta)
    index.write_text(json.dumps(meta))


def test_reader_refuses_other_versions_and_formats(tmp_path):
    ds = _write(tmp_path / "ds")
    _edit_json(ds, lambda m: m.update(version=3))
    with pytest.raises(InputError, match="version 3; this Roundtable reads version 2"):
        Dataset.load(ds)
    _edit_json(ds, lambda m: m.update(version=1))  # written before the quality flags
    with pytest.raises(InputError, match="version 1; .* run task=preprocess on its source again"):
        Dataset.load(ds)
    _edit_json(ds, lambda m: m.update(version=2, format="something-else"))
    with pytest.raises(InputError, match="not a roundtable-dataset"):
        Dataset.load(ds)


def test_reader_names_what_is_missing_or_damaged(tmp_path):
    with pytest.raises(InputError, match="dataset.json is missing"):
        Dataset.load(tmp_path / "nowhere")
    ds = _write(tmp_path / "ds")
    (ds / "dataset.json").write_text('{"format": "roundtable-dataset", "vers')
    with pytest.raises(InputError, match="damaged"):
        Dataset.load(ds)
    ds = _write(tmp_path / "ds")
    (ds / "images" / "00012.png").unlink()
    with pytest.raises(InputError, match="00012.png is missing"):
        Dataset.load(ds)
    ds = _write(tmp_path / "ds")
    _edit_json(ds, lambda m: m["frames"][1].update(camera_to_head=[[1, 0], [0, 1]]))
    with pytest.raises(InputError, match=r"frames\[1\].*camera_to_head"):
        Dataset.load(ds)
    ds = _write(tmp_path / "ds")
    _edit_json(ds, lambda m: m["frames"][0].pop("expression"))
    with pytest.raises(InputError, match="expression"):
        Dataset.load(ds)


def test_a_damaged_png_fails_when_read(tmp_path):
    ds = _write(tmp_path / "ds")
    (ds / "masks" / "00014.png").write_bytes(b"\x89PNG not really")
    loaded = Dataset.load(ds)
    with pytest.raises(InputError, match="00014.png cannot be decoded"):
        loaded.masks()


def test_unknown_split_is_a_config_error(tmp_path):
    ds = Dataset.load(_write(tmp_path / "ds"))
    with pytest.raises(ConfigError, match="unknown split 'test'"):
        ds.images("test")


def _outside_png(tmp_path):
    """A valid PNG of the dataset's size outside the dataset folder."""
    import cv2

    path = tmp_path / "outside.png"
    cv2.imwrite(str(path), np.zeros((H, W, 3), np.uint8))
    return path


@pytest.mark.parametrize("key", ["image", "mask"])
@pytest.mark.parametrize("path, match", [
    ("/etc/passwd", "leaves the dataset folder"),
    ("{outside}", "leaves the dataset folder"),  # absolute, to a real PNG
    ("../outside.png", "leaves the dataset folder"),
    ("images/../../outside.png", "leaves the dataset folder"),
    ("images/link.png", r"leads outside the dataset folder .* \(through a symlink"),
])
def test_reader_refuses_paths_that_leave_the_dataset(tmp_path, key, path, match):
    """dataset.json is untrusted: no path in it may make training read a file elsewhere."""
    ds = _write(tmp_path / "ds")
    outside = _outside_png(tmp_path)
    (ds / "images" / "link.png").symlink_to(outside)
    _edit_json(ds, lambda m: m["frames"][1].update({key: path.format(outside=outside)}))
    with pytest.raises(InputError, match=rf"frames\[1\] \(id 12\): {key}: path .*{match}"):
        Dataset.load(ds)


def test_reader_refuses_novel_view_and_face_model_paths_outside(tmp_path):
    frames = _frames()
    view = NovelViewRecord(frame=frames[0].id, seat=1, image=frames[0].image,
                           mask=frames[0].mask, camera_to_head=frames[1].camera_to_head,
                           intrinsics=frames[0].intrinsics)
    model = tmp_path / "model.npz"
    np.savez(model, mean=np.zeros((L, 3)))
    ds = _write(tmp_path / "ds", frames, novel_views=[view], face_model=model)
    _edit_json(ds, lambda m: m["novel_views"][0].update(image="../outside.png"))
    with pytest.raises(InputError, match=r"novel_views\[0\]: image: path .*leaves"):
        Dataset.load(ds)
    ds = _write(tmp_path / "ds", frames, face_model=model)
    _edit_json(ds, lambda m: m.update(face_model=str(model)))
    with pytest.raises(InputError, match="face model: path .*leaves"):
        Dataset.load(ds)


@pytest.mark.parametrize("field, edit, match", [
    ("camera_to_head", lambda c: c[0].__setitem__(3, 1e30), r"translation \[1e\+30, .* m is "
     "outside the plausible range"),
    ("camera_to_head", lambda c: c[2].__setitem__(3, 1e300), r"translation .*1e\+300.* m is "
     "outside the plausible range"),
    ("camera_to_head", lambda c: c[0].__setitem__(0, 1e300), "not a rigid transform"),
    ("intrinsics", lambda k: k[0].__setitem__(0, 1e300), "1e\\+300 px is outside the plausible"),
])
def test_reader_refuses_implausible_cameras_naming_frame_and_value(tmp_path, field, edit, match):
    ds = _write(tmp_path / "ds")
    _edit_json(ds, lambda m: edit(m["frames"][2][field]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow warning on the way
        with pytest.raises(InputError, match=rf"frames\[2\] \(id 14\)\.{field}.*{match}"):
            Dataset.load(ds)
