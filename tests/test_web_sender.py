"""The page's sender maths (framework/inference/web/page/pose.js) in headless Chromium: the
head pose and expression code it computes from a face's landmarks are the numbers
plugins/pose/landmark.py computes from the same landmarks (issue 30: to 1e-4)."""

from __future__ import annotations

import base64
import json
import time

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


# ---------------------------------------------------------------- the page's camera, sending

#: the page's (MediaPipe for the web) landmarks against the framework's landmarker on the same
#: frame, and what follows from them (measured on single_face.mp4's first frame at 640x360:
#: mean 0.5 px, max 2.2 px; rotation 0.5 deg, translation 3.7 mm, code L2 2.2 of a code of
#: norm 4.7 -- the fitted code amplifies sub-pixel landmark differences; a blendshape avatar's
#: scores come from the landmarker itself)
LANDMARKER = {"mean_px": 1.5, "rotation_deg": 1.5, "translation_mm": 10.0, "code_l2": 3.5}


@pytest.fixture(scope="module")
def camera_call(tmp_path_factory):
    """A table of alice and bob (one real-clip Gaussian avatar, two owners' keys), alice's
    key file, and a fake camera playing single_face.mp4's first frame."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from framework.data.video import read_frames
    from framework.inference.web.package import export_web
    from framework.inference.web.provenance import consent_record
    from framework.rendering.avatar import load_avatar
    from framework.training.trainer import Trainer
    from tests.browser import write_y4m
    from tests.test_gaussian_field import splat_cfg

    root = tmp_path_factory.mktemp("camera")
    clip = shared_file("single_face.mp4")
    dataset = _preprocessed(clip, root)
    trainer = Trainer(splat_cfg(dataset, root, "train.steps=2"), dataset, root, "cpu")
    trainer.run()
    avatar = load_avatar(trainer.ckpt_path)
    keys = {name: Ed25519PrivateKey.generate() for name in ("alice", "bob")}
    for name, key in keys.items():
        export_web(avatar, root / "table" / name, consent_record(key, name, clip), key.sign)
    frame = read_frames(clip, max_frames=1)[0].image
    other = read_frames(shared_file("carphone.mp4"), max_frames=1)[0].image
    mallory = Ed25519PrivateKey.generate()  # a key that signed no package of this table
    (root / "mallory.pem").write_bytes(mallory.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption()))
    for name, key in keys.items():
        (root / f"{name}.pem").write_bytes(key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption()))
    return {"root": root, "keys": keys, "avatar": avatar, "frame": frame, "clip": clip,
            "checkpoint": trainer.ckpt_path,
            "camera": write_y4m([frame] * 30, root / "camera.y4m"),
            "other_camera": write_y4m([other] * 30, root / "other.y4m")}


def test_a_page_joins_with_its_camera_and_sends_what_the_python_sender_would(camera_call):
    import asyncio

    import aiohttp
    import cv2
    import torch

    from framework.core.config import RenderConfig
    from framework.data.face_model import FaceModel
    from framework.data.landmarks.mediapipe import MediaPipeLandmarks
    from framework.geometry.cameras import intrinsics_from_fov
    from framework.inference.web.participant import Participant
    from framework.inference.web.provenance import public_hex
    from framework.inference.web.relay import Relay
    from framework.inference.web.server import page_cameras, serving
    from plugins.pose.landmark import LandmarkPose
    from tests.browser import page_until

    c = camera_call
    roster = {name: public_hex(key) for name, key in c["keys"].items()}
    relay = Relay("call-cam", roster, log=lambda line: None)
    pose_opts = {"fov_deg": 60.0, "intrinsics": None, "expression_ridge": 0.1}
    config = {"call": "call-cam", "cameras": page_cameras(["bob"], RenderConfig(), 32),
              "roster": roster, "pose": pose_opts}
    loop = asyncio.new_event_loop()

    def run(coro):
        return asyncio.run_coroutine_threadsafe(coro, loop).result(60)

    with serving(c["root"] / "table", page_config=config, app=relay.app(), loop=loop) as url, \
            browser(camera=c["camera"]) as context:
        async def join():  # made on the server's loop: aiortc binds to the running loop
            bob = Participant("bob", c["keys"]["bob"], "call-cam", roster)
            async with aiohttp.ClientSession() as session:
                await bob.join(session, url.rsplit("/", 1)[0])
            return bob
        bob = run(join())
        page = context.new_page()
        page.goto(url + "?me=alice")
        page_until(page, "() => window.roundtable.sender", "the join button")
        page.click("#camera")  # no key chosen yet: one line, nothing sent
        page_until(page, "() => window.roundtable.sender.error", "the refusal")
        assert page.inner_text("#sending") == "refused: choose your avatar's key file first"
        page.set_input_files("#key", str(c["root"] / "alice.pem"))
        page.evaluate("() => { window.roundtable.sender.error = null; }")
        page.click("#camera")
        page_until(page, "() => window.roundtable.sender.sent >= 5 || window.roundtable.sender"
                         ".error", "five code packets sent", timeout=240)
        assert page.evaluate("() => window.roundtable.sender.error") is None
        page.evaluate("() => { window.roundtable.sender.stopped = true; }")
        page_until(page, "() => document.getElementById('sending').textContent"
                         ".startsWith('stopped')", "the camera stopped")
        last = page.evaluate("() => window.roundtable.sender.last")
        run(asyncio.sleep(0.5))
        received = bob.streams["alice"].last
        assert received.frame == last["frame"]
        run(bob.close())
        run(relay.close())
    # the packets reach the other participant verified, carrying the page's numbers
    assert bob.refusals == [] and bob.received()["alice"] >= 5
    np.testing.assert_allclose(received.code, np.float16(last["code"]), atol=1e-3)
    # the page's pose and code are landmark.py's on the page's own landmarks
    model = FaceModel(**{k: np.asarray(v) for k, v in c["avatar"].face_model.items()
                         if k in ("mean", "expression_basis", "stable", "identity_basis",
                                  "identity", "stable_weights")})
    estimator = LandmarkPose(LandmarkPose.Config(name="landmark", **pose_opts), model)
    normalise = lambda code: c["avatar"].normalise(torch.as_tensor(code, dtype=torch.float32))\
        .numpy()  # noqa: E731
    own = estimator.estimate(np.array(last["landmarks"]), np.array(last["K"]))
    R = cv2.Rodrigues(np.array(last["pose"][:3]))[0]
    np.testing.assert_allclose(R, own.head_to_camera[:3, :3], atol=1e-5)
    np.testing.assert_allclose(last["pose"][3:], own.head_to_camera[:3, 3], atol=1e-6)
    np.testing.assert_allclose(last["code"], normalise(own.expression), atol=1e-3)
    # ... and close to the Python sender's on the same frame (another landmarker build)
    h, w = c["frame"].shape[:2]
    python = MediaPipeLandmarks(None, 0.5, 0.5).detect(c["frame"])
    live = estimator.estimate(python.points_2d, intrinsics_from_fov(60.0, w, h))
    gap = np.linalg.norm(python.points_2d - np.array(last["landmarks"]), axis=1)
    cos = (np.trace(live.head_to_camera[:3, :3].T @ R) - 1) / 2
    measured = {"mean_px": float(gap.mean()),
                "rotation_deg": float(np.degrees(np.arccos(np.clip(cos, -1, 1)))),
                "translation_mm": float(np.abs(live.head_to_camera[:3, 3] - last["pose"][3:])
                                        .max() * 1e3),
                "code_l2": float(np.linalg.norm(normalise(live.expression) - last["code"]))}
    print("page vs the Python sender on the same frame:", json.dumps(measured))
    for key, limit in LANDMARKER.items():
        assert measured[key] <= limit, (key, measured[key])


def test_two_browsers_hold_a_call_through_task_serve_each_drawing_the_other(camera_call):
    """Issue 30's whole call: one ``task=serve serve.relay=true serve.web_package=<both
    packages>`` process, two Chromiums, each with a fake camera on another clip, each sending
    its codes and drawing the other (as the rasteriser renders the codes sent, at the camera
    the page drew with); a page holding a key that signed no package of the table cannot send."""
    import torch

    from framework.core.config import InferenceConfig
    from tests.browser import ServeProcess, browsers, page_until

    c, size = camera_call, 32
    served = ServeProcess([f"avatar={c['checkpoint']}", f"stream.source={c['clip']}",
                           f"stream.size={size}", f"serve.web_package={c['root'] / 'table'}",
                           "serve.relay=true"], c["root"] / "serve")
    try:
        url = served.url(timeout=600)
        with browsers([c["camera"], c["other_camera"]]) as contexts:
            pages = {}
            for name, context in zip(("alice", "bob"), contexts):
                page = pages[name] = context.new_page()
                page.goto(f"{url}avatar?me={name}")
                page_until(page, "() => window.roundtable.sender && window.roundtable.relay",
                           f"{name}'s page in the call", timeout=180)
                page.set_input_files("#key", str(c["root"] / f"{name}.pem"))
                page.click("#camera")
            for name, page in pages.items():
                page_until(page, "() => window.roundtable.sender.sent >= 3 && window.roundtable"
                                 ".seats[0].renderedFrame !== null || window.roundtable.sender"
                                 ".error", f"{name} sending and drawing", timeout=300)
                assert page.evaluate("() => window.roundtable.sender.error") is None
            for page in pages.values():
                page.evaluate("() => { window.roundtable.sender.stopped = true; }")
            time.sleep(2.0)  # the last packets drawn
            drawn = {name: page.evaluate("""() => { const s = window.roundtable.seats[0];
                         return [s.name, s.stream.last.code, s.shown(), s.stream.counts,
                                 s.lastCamera]; }""") for name, page in pages.items()}
            # a page whose key signed no package of this table: refused at the relay
            intruder = contexts[0].new_page()
            intruder.goto(f"{url}avatar?me=bob")
            page_until(intruder, "() => window.roundtable.sender", "the intruder's page")
            intruder.set_input_files("#key", str(c["root"] / "mallory.pem"))
            intruder.click("#camera")
            page_until(intruder, "() => window.roundtable.sender.error", "the relay's refusal",
                       timeout=120)
            refused = intruder.inner_text("#sending")
        assert served.interrupt() == 0
    finally:
        served.close()
    renderer = c["avatar"].renderer(InferenceConfig(kernels="warp"))
    for viewer, (other, code, shown, counts, camera) in drawn.items():
        assert other != viewer and counts["forged"] == 0 and counts["accepted"] >= 3
        K, c2h = (torch.as_tensor(camera[k], dtype=torch.float32) for k in ("K", "camToHead"))
        truth = renderer.render_view(K, c2h, size, size, renderer.prepare(
            torch.tensor(code, dtype=torch.float32)))["rgb"].clamp(0, 1).numpy()
        image = np.frombuffer(base64.b64decode(shown), np.uint8).reshape(size, size, 4)[
            ..., :3] / 255.0
        psnr = -10 * np.log10(max(np.mean((image - truth) ** 2), 1e-20))
        print(f"{viewer}'s draw of {other}: {psnr:.1f} dB against the rasteriser")
        assert psnr >= 35.0
    assert refused.startswith("refused: the relay refused to join:"), refused


def test_joining_says_what_stops_it_in_one_line_and_the_seats_carry_on(camera_call, tmp_path):
    """No face in view (a clip without one), no camera at all, a relay that is gone: each is
    one line beside the button; the page's seat still draws."""
    import asyncio

    from framework.core.config import RenderConfig
    from framework.data.video import read_frames
    from framework.inference.web.provenance import public_hex
    from framework.inference.web.relay import Relay
    from framework.inference.web.server import page_cameras, serving
    from tests.browser import browsers, page_until, write_y4m

    c = camera_call
    empty = read_frames(shared_file("no_face.mp4"), max_frames=1)[0].image
    no_face = write_y4m([empty] * 30, tmp_path / "no_face.y4m")
    roster = {name: public_hex(key) for name, key in c["keys"].items()}
    relay = Relay("call-lines", roster, log=lambda line: None)
    config = {"call": "call-lines", "roster": roster, "cameras": page_cameras(
        ["alice", "bob"], RenderConfig(), 32), "pose": {"fov_deg": 60.0, "intrinsics": None,
                                                       "expression_ridge": 0.1}}
    loop = asyncio.new_event_loop()
    lines = {}
    with serving(c["root"] / "table", page_config=config, app=relay.app(), loop=loop) as url, \
            browsers([no_face, None]) as (faceless, cameraless):
        for key, context in (("no face", faceless), ("no camera", cameraless)):
            page = context.new_page()
            page.goto(f"{url}?me=alice")
            page_until(page, "() => window.roundtable.sender && window.roundtable.relay", key)
            page.set_input_files("#key", str(c["root"] / "alice.pem"))
            page.click("#camera")
            page_until(page, "() => document.getElementById('sending').className === "
                             "'refused'", key, timeout=240)
            lines[key] = page.inner_text("#sending")
            assert page.evaluate("() => window.roundtable.seats[0].ready")  # bob's seat
        asyncio.run_coroutine_threadsafe(relay.close(), loop).result(30)
    assert lines["no face"] == "no face in view: nothing is sent until one is"
    assert lines["no camera"].startswith("refused: the camera was refused: ")
