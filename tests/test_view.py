"""task=view: viser's camera is the renderer's, preview-then-refine, and a real browser."""

import math
import threading
import time

import numpy as np
import pytest
from omegaconf import OmegaConf

from framework.inference.viewer import RenderSchedule, viser_camera
from tests.browser import browser
from tests.conftest import compose
from tests.tiny_avatar import DATA


def _wait(condition, what: str, timeout: float = 60.0):
    """Poll ``condition`` until it holds; fails naming ``what`` (a deadline, not a timing)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_viser_camera_is_the_renderers_camera():
    from scipy.spatial.transform import Rotation

    from framework.geometry.cameras import table_seats

    for _, c2h in table_seats(compose().render, 64):
        x, y, z, w = Rotation.from_matrix(c2h[:3, :3]).as_quat()
        K, back, h, w_px = viser_camera((w, x, y, z), c2h[:3, 3], math.radians(30), 1.5, 40)
        np.testing.assert_allclose(back, c2h, atol=1e-12)
        assert (h, w_px) == (40, 60)
        # a vertical fov of 30 degrees spans the image height; the principal point is central
        assert K[1, 1] == pytest.approx(20 / math.tan(math.radians(15)))
        assert K[0, 0] == K[1, 1] and (K[0, 2], K[1, 2]) == (30, 20)


def test_refiner_previews_a_change_at_once_and_refines_once_settled():
    r = RenderSchedule(preview=16, size=64, settle_s=0.3)
    assert r.next(0.0) is None and r.due_in(0.0) is None  # nothing to show yet
    r.changed(0.0)  # a tab connects
    assert r.next(0.0) == 16
    assert r.next(0.1) is None and r.due_in(0.1) == pytest.approx(0.2)
    assert r.next(0.3) == 64  # settled: refined once
    assert r.next(5.0) is None and r.due_in(5.0) is None
    r.changed(6.0)
    r.changed(6.1)  # moving on: one preview answers both changes
    assert r.next(6.15) == 16 and r.next(6.2) is None
    assert r.next(6.39) is None and r.next(6.4) == 64  # settle counts from the last change
    same = RenderSchedule(preview=64, size=64, settle_s=0.3)  # nothing to refine
    same.changed(0.0)
    assert same.next(0.0) == 64 and same.next(9.0) is None


def test_viewer_in_a_real_browser(tiny_avatar, artefacts):
    """The page loads, renders arrive (previews, then a refined one), and a seat button puts
    the camera exactly on that seat of the round table."""
    from framework.core.config import inference_options
    from framework.rendering.avatar import load_avatar
    from framework.inference.viewer import Viewer, clip_codes

    cfg = compose(DATA + ["task=view", "view.port=0", "view.size=48", "view.preview_size=16",
                          "view.settle_s=0.2"])
    avatar = load_avatar(tiny_avatar)
    before = set(threading.enumerate())
    viewer = Viewer(avatar, avatar.renderer(inference_options(cfg)), cfg.render,
                    clip_codes(avatar), OmegaConf.to_object(cfg.view))
    try:
        with browser() as context:
            page = context.new_page()
            page.goto(viewer.url)
            page.wait_for_selector("text=samples per ray", timeout=60_000)  # a render arrived
            _wait(lambda: any(r.height == 48 for r in viewer.last.values()), "a refined view")
            page.get_by_role("button", name="3", exact=True).click()
            seat = np.asarray(viewer.seats[2])
            _wait(lambda: any(np.allclose(r.camera_to_head, seat, atol=1e-4)
                              for r in viewer.last.values()), "a render from seat 3")
            page.screenshot(path=str(artefacts / "view.png"))
    finally:
        viewer.stop()
    assert viewer.renders >= 2 and viewer.tabs_seen == 1
    left = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    assert not [t.name for t in left if t.name == "roundtable-viewer"]
