"""The page's sender maths (framework/inference/web/page/pose.js) in headless Chromium: the
head pose and expression code it computes from a face's landmarks are the numbers
plugins/pose/landmark.py computes from the same landmarks (issue 30: to 1e-4)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.browser import browser
from tests.conftest import REPO, shared_file

POSE_JS = REPO / "framework" / "inference" / "web" / "page" / "pose.js"
#: rotation (degrees), translation (mm) and code (units of the unit-scaled basis)
TOLERANCE = {"rotation_deg": 1e-4, "translation_mm": 1e-4, "code": 1e-4}


def _page_poses(frames, face, ridge):
    with browser() as context:
        page = context.new_page()
        page.set_content("<html></html>")
        return page.evaluate(
            """async ([src, face, frames, ridge]) => {
                 const url = URL.createObjectURL(new Blob([src], {type: "text/javascript"}));
                 const {landmarkPose} = await import(url);
                 return frames.map(f => landmarkPose(face, f.landmarks, f.K, ridge));
               }""", [POSE_JS.read_text(), face, frames, ridge])


def _compare(model, frames_2d, intrinsics):
    from plugins.pose.landmark import LandmarkPose

    pose = LandmarkPose(LandmarkPose.Config(name="landmark"), model)
    truth = [pose.estimate(lm, K) for lm, K in zip(frames_2d, intrinsics)]
    face = {"mean": model.mean.tolist(), "identityBasis": model.identity_basis.tolist(),
            "identity": model.identity.tolist(), "expressionBasis":
            model.expression_basis.tolist(), "stable": model.stable.tolist()}
    got = _page_poses([{"landmarks": np.asarray(lm).tolist(), "K": np.asarray(K).tolist()}
                       for lm, K in zip(frames_2d, intrinsics)], face, pose.cfg.expression_ridge)
    worst = dict.fromkeys(TOLERANCE, 0.0)
    for obs, page in zip(truth, got):
        R, T = np.array(page["R"]).reshape(3, 3), obs.head_to_camera
        cos = (np.trace(T[:3, :3].T @ R) - 1) / 2
        worst["rotation_deg"] = max(worst["rotation_deg"],
                                    float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
        worst["translation_mm"] = max(worst["translation_mm"],
                                      float(np.abs(T[:3, 3] - page["t"]).max() * 1e3))
        worst["code"] = max(worst["code"], float(np.abs(obs.expression - page["code"]).max()))
    print("page vs landmark.py, worst:", json.dumps(worst))
    for key, limit in TOLERANCE.items():
        assert worst[key] <= limit, (key, worst[key])


def test_the_page_pose_and_code_are_landmark_py_s_on_the_sphere(sphere):
    from framework.data.face_model import FaceModel

    _compare(FaceModel.load(sphere.root / "face_model.npz"), sphere.landmarks(),
             sphere.intrinsics())


def test_the_page_pose_and_code_are_landmark_py_s_on_a_real_clip(tmp_path):
    """MediaPipe's 478 landmarks of single_face.mp4's first frames (the shared clip), and the
    face model a preprocess builds from them."""
    from framework.data.face_model import FaceModel

    clip = shared_file("single_face.mp4")
    dataset = _preprocessed(clip, tmp_path)
    _compare(FaceModel.load(dataset.root / "face_model.npz"), dataset.landmarks(),
             dataset.intrinsics())


def _preprocessed(clip, tmp_path):
    from omegaconf import OmegaConf

    from framework.core import registry
    from framework.core.discovery import load_plugins
    from framework.data.dataset import Dataset

    data = {"name": "video", "source": str(clip), "progress": False, "stride": 10,
            "max_frames": 12, "image_size": 64,
            "landmark_model": str(shared_file("face_landmarker.task")),
            "segmentation_model": str(shared_file("selfie_segmentation.tflite"))}
    cfg = OmegaConf.create({"task": {"name": "preprocess"}, "data": data,
                            "pose": {"name": "threedmm", "iterations": 10}})
    load_plugins()
    registry.build("task", cfg.task, where="task").run(cfg, tmp_path)
    return Dataset.load(tmp_path / "dataset")
