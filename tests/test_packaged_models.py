"""The MediaPipe models shipped as package data: manifest, verification on load, overrides,
and a non-editable install that runs them from a folder with no ../shared beside it."""

import hashlib
import io
import json
import os
import shutil
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import numpy as np
import pytest

from framework.data import models
from framework.data.models import FACE_LANDMARKER, SELFIE_SEGMENTATION
from framework.core.errors import InputError
from tests.conftest import REPO, SHARED_DATA

PACKAGE_DIR = REPO / "framework" / "data" / "models"


def test_manifest_lists_both_models_with_their_digests():
    digests = models.manifest()
    assert set(digests) == {FACE_LANDMARKER, SELFIE_SEGMENTATION}
    for name, digest in digests.items():
        location, content = models.packaged_model(name)
        assert Path(location).name == name
        assert hashlib.sha256(content).hexdigest() == digest
    for notice in ("LICENSE", "README.md"):
        assert (PACKAGE_DIR / notice).is_file()
    assert "Apache License" in (PACKAGE_DIR / "LICENSE").read_text()


def _fake_package(tmp_path, monkeypatch, damage: str):
    """The package's models copied to ``tmp_path`` with one byte of ``damage`` flipped, and
    ``framework.data.models`` pointed at the copy."""
    copy = tmp_path / "models"
    shutil.copytree(PACKAGE_DIR, copy, ignore=shutil.ignore_patterns("__pycache__"))
    data = bytearray((copy / damage).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / damage).write_bytes(bytes(data))
    monkeypatch.setattr(models, "resources", types.SimpleNamespace(files=lambda _: copy))
    return copy, hashlib.sha256(bytes(data)).hexdigest()


@pytest.mark.parametrize("name", [FACE_LANDMARKER, SELFIE_SEGMENTATION])
def test_a_damaged_packaged_model_fails_with_one_line_naming_both_digests(
        tmp_path, monkeypatch, name):
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.data.masks import SelfieSegmenter

    expected = models.manifest()[name]
    copy, actual = _fake_package(tmp_path, monkeypatch, name)
    load = MediaPipeLandmarks if name == FACE_LANDMARKER else SelfieSegmenter
    with pytest.raises(InputError) as err:
        load()
    message = str(err.value)
    assert "\n" not in message
    assert str(copy / name) in message and expected in message and actual in message


def test_a_user_model_overrides_without_matching_the_packaged_digest(tmp_path):
    """A re-zipped bundle (same members, other bytes) is a valid model with another digest."""
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks

    _, content = models.packaged_model(FACE_LANDMARKER)
    mine = tmp_path / "mine.task"
    with zipfile.ZipFile(io.BytesIO(content)) as src, \
            zipfile.ZipFile(mine, "w", zipfile.ZIP_STORED) as dst:
        for member in src.namelist():
            dst.writestr(member, src.read(member))
    assert hashlib.sha256(mine.read_bytes()).hexdigest() != models.manifest()[FACE_LANDMARKER]
    landmarker = MediaPipeLandmarks(mine)
    assert landmarker.model_path == str(mine) and landmarker.layout.num_landmarks == 478
    with pytest.raises(InputError, match="does not exist .*ROUNDTABLE_FACE_LANDMARKER"):
        MediaPipeLandmarks(tmp_path / "missing.task")


def test_default_paths_are_the_packaged_models_and_env_variables_override(monkeypatch):
    import framework.data.video  # noqa: F401  (the video schema)
    from framework.data.schema import resolve_data_config

    for var in ("ROUNDTABLE_FACE_LANDMARKER", "ROUNDTABLE_SEGMENTATION"):
        monkeypatch.delenv(var, raising=False)
    data = resolve_data_config({"name": "video", "source": "clip.mp4"})
    assert data.landmark_model is None and data.segmentation_model is None  # packaged
    monkeypatch.setenv("ROUNDTABLE_FACE_LANDMARKER", "/models/face.task")
    monkeypatch.setenv("ROUNDTABLE_SEGMENTATION", "/models/seg.tflite")
    data = resolve_data_config({"name": "video", "source": "clip.mp4"})
    assert (data.landmark_model, data.segmentation_model) == ("/models/face.task",
                                                              "/models/seg.tflite")
    data = resolve_data_config({"name": "video", "source": "clip.mp4",
                                "landmark_model": "/mine.task"})
    assert data.landmark_model == "/mine.task"


_INSTALLED_CHECK = """
import json, sys
import cv2, numpy as np
import framework
from framework.data.landmarks.mediapipe import MediaPipeLandmarks
from framework.data.masks import SelfieSegmenter
from framework.data.models import FACE_LANDMARKER, SELFIE_SEGMENTATION, packaged_model

image = cv2.cvtColor(cv2.imread(sys.argv[1]), cv2.COLOR_BGR2RGB)
landmarker, segmenter = MediaPipeLandmarks(), SelfieSegmenter()
found = landmarker.detect(image)
mask = segmenter(image)
print(json.dumps({
    "framework": framework.__file__,
    "models": [packaged_model(n)[0] for n in (FACE_LANDMARKER, SELFIE_SEGMENTATION)],
    "landmarker": str(landmarker.model_path),
    "points": None if found is None else found.points_2d.tolist(),
    "mask_mean": float((mask > 0).mean()),
    "mask_at_face": None if found is None else
        int(mask[tuple(np.round(found.points_2d.mean(0)[::-1]).astype(int))]),
}))
"""


@pytest.mark.slow
def test_packaged_models_run_from_a_non_editable_install(tmp_path):
    """Install a copy of the source with pip (not editable) into a target folder and run the
    landmarker and the segmenter from an empty folder: the defaults must find the packaged,
    verified models. On a frame of the shared clip a face must be found; without ../shared the
    models still load and run, on a synthetic image."""
    import cv2

    src, site, run = tmp_path / "src", tmp_path / "site", tmp_path / "run"
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build")
    for part in ("framework", "plugins", "conf"):
        shutil.copytree(REPO / part, src / part, ignore=skip)
    for part in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / part, src / part)
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                          "--no-build-isolation", "--no-index", "--target", str(site),
                          str(src)], capture_output=True, text=True, timeout=300)
    assert pip.returncode == 0, pip.stderr[-2000:]
    installed = site / "framework" / "data" / "models"
    for name in (FACE_LANDMARKER, SELFIE_SEGMENTATION, "SHA256SUMS", "LICENSE", "README.md"):
        assert (installed / name).is_file(), f"{name} is not in the installed package"

    run.mkdir()
    assert not (run.parent / "shared").exists()
    clip = SHARED_DATA / "single_face.mp4"
    if clip.is_file():
        from framework.data.video import read_frames

        image = read_frames(clip, start=40, max_frames=1)[0].image
    else:  # no real face: the models must still load, verify and run
        ramp = np.linspace(0, 255, 320, dtype=np.uint8)
        image = np.repeat(np.stack([ramp, ramp[::-1], np.full_like(ramp, 128)], -1)[None],
                          240, 0)
    cv2.imwrite(str(run / "frame.png"), np.ascontiguousarray(image[..., ::-1]))
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROUNDTABLE_FACE_LANDMARKER", "ROUNDTABLE_SEGMENTATION")}
    env["PYTHONPATH"] = str(site)
    proc = subprocess.run([sys.executable, "-c", _INSTALLED_CHECK, "frame.png"], cwd=run,
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(out["framework"]).is_relative_to(site)  # the installed copy, not the checkout
    assert all(Path(p).is_relative_to(installed) for p in out["models"] + [out["landmarker"]])
    if clip.is_file():
        points = np.asarray(out["points"])
        assert points.shape == (478, 2)
        h, w = image.shape[:2]
        assert (points >= 0).all() and (points[:, 0] <= w).all() and (points[:, 1] <= h).all()
        assert out["mask_at_face"] == 255 and 0.1 < out["mask_mean"] < 0.7
    else:
        assert 0.0 <= out["mask_mean"] <= 1.0
