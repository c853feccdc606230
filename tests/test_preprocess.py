"""task=preprocess end to end: real clip -> valid dataset; a clip without a face fails clearly."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from framework.core import registry
from framework.core.discovery import load_plugins
from framework.core.errors import ConfigError, InputError

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not (DATA / "face_landmarker.task").exists(),
                                reason=f"real test data not found in {DATA}")


THREEDMM = {"name": "threedmm"}


def _run(tmp_path, data, pose=THREEDMM, **task):
    load_plugins()
    cfg = OmegaConf.create({"task": {"name": "preprocess", **task}, "data": data, "pose": pose})
    job = registry.build("task", cfg.task, where="task")
    return job.run(cfg, tmp_path)


def _video(source, **extra):
    return {"name": "video", "source": str(source), "progress": False,
            "landmark_model": str(DATA / "face_landmarker.task"),
            "segmentation_model": str(DATA / "selfie_segmentation.tflite"), **extra}


def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="data.source is empty"):
        _run(tmp_path, {"name": "video"})
    with pytest.raises(ConfigError, match="needs a data source"):
        _run(tmp_path, None)
    with pytest.raises(ConfigError, match="needs a pose estimator: pose=<name>"):
        _run(tmp_path, {"name": "synthetic"}, pose=None)
    with pytest.raises(ConfigError, match="data.mask"):
        _run(tmp_path, _video("x.mp4", mask="magic"))
    with pytest.raises(ConfigError, match="novel_every"):
        _run(tmp_path, _video("x.mp4"), novel_every=-1)
    with pytest.raises(ConfigError, match="max_appearance_change"):
        _run(tmp_path, _video("x.mp4"), max_appearance_change=0.0)
    with pytest.raises(ConfigError, match="max_fit_ratio"):
        _run(tmp_path, _video("x.mp4"), max_fit_ratio=0.5)


@needs_data
@pytest.mark.slow
def test_real_clip_preprocesses_end_to_end(tmp_path):
    from framework.data.dataset import Dataset
    from framework.geometry.cameras import project_points
    from framework.geometry.rigid import invert_rigid, is_rigid

    metrics = _run(tmp_path, _video(DATA / "single_face.mp4", stride=3, image_size=96),
                   pose={"name": "threedmm", "iterations": 30})
    assert metrics["frames"] == 24 and metrics["skipped_frames"] == 0
    assert metrics["excluded_frames"] == 0  # nothing covers the face in this clip
    assert metrics["residual_after_mm"] <= metrics["residual_before_mm"]
    ds = Dataset.load(tmp_path / "dataset")
    assert ds.images().shape == (24, 96, 96, 3)
    assert ds.images("val").shape[0] == 2  # the last 10% of 24 frames
    assert ds.ids("val").min() > ds.ids("train").max()
    masks = ds.masks()
    assert 0.2 < masks.mean() < 0.9  # a person, not everything or nothing
    assert all(is_rigid(c) for c in ds.cameras())
    assert np.all(ds.cameras()[:, 2, 3] < -0.2)  # a webcam in front of the face (z < 0)
    assert (tmp_path / "contact_sheet.png").stat().st_size > 10_000
    assert (tmp_path / "correction_residuals.png").exists()
    # the stored crop camera reprojects the face model onto the stored crop landmarks
    from framework.data.face_model import FaceModel

    model = FaceModel.load(tmp_path / "dataset" / "face_model.npz")
    i = 5
    uv, _ = project_points(ds.intrinsics()[i], invert_rigid(ds.cameras()[i]),
                           model.shape(ds.expressions()[i]))
    err = np.linalg.norm(uv - ds.landmarks()[i], axis=1)
    assert np.median(err[model.stable]) < 1.5  # crop pixels (96 px crop)


@needs_data
def test_no_face_clip_fails_clearly(tmp_path):
    with pytest.raises(InputError, match="no face found in any of the .* frames of .*no_face.mp4"):
        _run(tmp_path, _video(DATA / "no_face.mp4", stride=10, mask="hull"))
    assert not (tmp_path / "dataset").exists()


@pytest.mark.skipif(importlib.util.find_spec("framework.data.synthetic") is None,
                    reason="the synthetic head (framework/data/synthetic.py) is not there yet")
@pytest.mark.slow
def test_synthetic_clip_preprocesses_with_ground_truth(tmp_path):
    from framework.data.dataset import Dataset

    data = {"name": "synthetic", "num_frames": 24, "image_size": 64}
    metrics = _run(tmp_path, data, pose={"name": "threedmm", "iterations": 30}, novel_every=12)
    ds = Dataset.load(tmp_path / "dataset")
    assert len(ds) == 24 and len(ds.novel_views()) > 0
    assert metrics["excluded_frames"] == 0 and ds.excluded() == {}  # a turning head is no occluder
    assert metrics["camera_rotation_error_deg"] < 1.0
    assert metrics["camera_translation_error_mm"] < 2.0  # 1% of a 20 cm head
    assert metrics["expression_min_correlation"] > 0.95


@needs_data
def test_blendshape_codes_drive_the_dataset(tmp_path):
    from framework.data.dataset import Dataset

    _run(tmp_path, _video(DATA / "single_face.mp4", stride=6, image_size=32, codes="blendshapes"),
         pose={"name": "threedmm", "iterations": 10})
    ds = Dataset.load(tmp_path / "dataset")
    assert ds.code_source == "blendshapes"
    assert ds.expression_dim == 52
    codes = ds.expressions()
    assert codes.min() >= 0.0 and codes.max() <= 1.0  # ARKit scores
    assert codes[:, 25].std() > 0  # jawOpen moves in a talking clip


def test_blendshape_codes_need_a_real_clip(tmp_path):
    with pytest.raises(ConfigError, match="data.codes=blendshapes needs"):
        _run(tmp_path, {"name": "synthetic", "num_frames": 2, "codes": "blendshapes"})
    with pytest.raises(ConfigError, match="data.codes"):
        _run(tmp_path, _video("x.mp4", codes="mood"))
