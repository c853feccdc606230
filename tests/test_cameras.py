"""Camera conventions: rays, projections, intrinsics updates, look-at, round-table seats."""

import math

import numpy as np
import pytest
import torch

from framework.core.errors import InputError
from framework.geometry.cameras import (crop_intrinsics, intrinsics_from_fov, look_at,
                                        opencv_to_opengl, pixel_rays, project_points,
                                        resize_intrinsics, round_table_seats)
from framework.geometry.rigid import invert_rigid, is_rigid

RNG = np.random.default_rng(0)


def _camera():
    K = np.array([[300.0, 0.0, 70.0], [0.0, 310.0, 50.0], [0.0, 0.0, 1.0]])
    c2h = look_at(np.array([0.2, -0.1, -0.6]), np.array([0.0, 0.02, 0.0]))
    return K, c2h


def test_fov_edge_projects_to_image_border():
    K = intrinsics_from_fov(60.0, 200, 100)
    point = np.array([[math.tan(math.radians(30.0)), 0.0, 1.0]])
    uv, depth = project_points(K, np.eye(4), point)
    np.testing.assert_allclose(uv, [[200.0, 50.0]], atol=1e-9)
    np.testing.assert_allclose(depth, [1.0])


def test_rays_pass_through_pixel_centres():
    K, c2h = _camera()
    pixels = np.array([[0, 0], [139, 99], [17, 42]])
    rays = pixel_rays(K, c2h, 100, 140, pixels=pixels)
    assert rays.origins.dtype == torch.float64
    np.testing.assert_allclose(rays.directions.norm(dim=-1).numpy(), 1.0, atol=1e-12)
    np.testing.assert_allclose(rays.origins.numpy(), np.repeat(c2h[None, :3, 3], 3, 0))
    points = (rays.origins + 0.37 * rays.directions).numpy()
    uv, _ = project_points(K, invert_rigid(c2h), points)
    np.testing.assert_allclose(uv, pixels + 0.5, atol=1e-9)


def test_full_image_rays_are_row_major():
    K, c2h = _camera()
    rays = pixel_rays(torch.tensor(K, dtype=torch.float32), torch.tensor(c2h, dtype=torch.float32),
                      4, 5)
    assert rays.directions.shape == (20, 3) and rays.directions.dtype == torch.float32
    sub = pixel_rays(K, c2h, 4, 5, pixels=np.array([[3, 2]]))  # column 3, row 2
    np.testing.assert_allclose(rays.directions[2 * 5 + 3].numpy(), sub.directions[0].numpy(),
                               atol=1e-6)


def test_per_ray_cameras_match_separate_calls():
    K, c2h = _camera()
    K2 = resize_intrinsics(K, 0.5, 0.5)
    c2h2 = look_at(np.array([-0.3, 0.0, -0.5]), np.zeros(3))
    pixels = np.array([[5, 6], [7, 8]])
    batched = pixel_rays(np.stack([K, K2]), np.stack([c2h, c2h2]), 100, 140, pixels=pixels)
    one = pixel_rays(K, c2h, 100, 140, pixels=pixels[:1])
    two = pixel_rays(K2, c2h2, 100, 140, pixels=pixels[1:])
    np.testing.assert_allclose(batched.directions.numpy(),
                               np.concatenate([one.directions, two.directions]), atol=1e-12)
    np.testing.assert_allclose(batched.origins.numpy(),
                               np.concatenate([one.origins, two.origins]), atol=1e-12)


def test_near_far_are_the_box_entry_and_exit():
    K, c2h = _camera()
    box = np.array([-0.1, -0.12, -0.1, 0.1, 0.15, 0.11])
    rays = pixel_rays(K, c2h, 100, 140, aabb=box)
    hit = rays.far > rays.near
    assert 0 < hit.sum() < len(rays)  # some rays hit the box, some miss it
    assert torch.equal(rays.near[~hit], rays.far[~hit])
    for t in (rays.near[hit], rays.far[hit]):
        p = (rays.origins[hit] + t[:, None] * rays.directions[hit]).numpy()
        on_face = np.isclose(p, box[:3], atol=1e-9) | np.isclose(p, box[3:], atol=1e-9)
        inside = (p >= box[:3] - 1e-9) & (p <= box[3:] + 1e-9)
        assert on_face.any(1).all() and inside.all()


def test_rays_are_differentiable_in_the_camera_pose():
    K, c2h = _camera()
    pixels = torch.tensor([[3, 4], [60, 20]])

    def directions(T):
        return pixel_rays(torch.tensor(K), T, 100, 140, pixels=pixels).directions

    T = torch.tensor(c2h, requires_grad=True)
    assert torch.autograd.gradcheck(directions, (T,))


def test_crop_and_resize_keep_projections_exact():
    K, c2h = _camera()
    points = RNG.uniform(-0.08, 0.08, size=(20, 3))
    h2c = invert_rigid(c2h)
    uv, _ = project_points(K, h2c, points)
    uv_crop, _ = project_points(crop_intrinsics(K, 12.0, 7.5), h2c, points)
    np.testing.assert_allclose(uv_crop, uv - [12.0, 7.5], atol=1e-9)
    uv_resized, _ = project_points(resize_intrinsics(K, 0.5, 2.0), h2c, points)
    np.testing.assert_allclose(uv_resized, uv * [0.5, 2.0], atol=1e-9)
    assert isinstance(crop_intrinsics(torch.tensor(K), 1, 2), torch.Tensor)


def test_opencv_to_opengl_is_an_involution_that_flips_y_and_z():
    _, c2h = _camera()
    gl = opencv_to_opengl(c2h)
    np.testing.assert_allclose(opencv_to_opengl(gl), c2h)
    np.testing.assert_allclose(-gl[:3, 2], c2h[:3, 2])  # OpenGL looks along -z
    np.testing.assert_allclose(gl[:3, 1], -c2h[:3, 1])  # and its y points up
    assert is_rigid(gl)


def test_look_at_frontal_camera_is_a_translation():
    c2h = look_at(np.array([0.0, 0.0, -0.7]), np.zeros(3))
    np.testing.assert_allclose(c2h, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.7],
                                              [0, 0, 0, 1.0]]), atol=1e-12)


def test_look_at_centres_the_target_and_keeps_up_up():
    K = intrinsics_from_fov(40.0, 64, 48)
    eye, target = np.array([0.3, -0.2, -0.5]), np.array([0.01, 0.02, 0.03])
    c2h = look_at(eye, target)
    assert is_rigid(c2h)
    uv, depth = project_points(K, invert_rigid(c2h), np.stack([target, target + [0, -0.05, 0]]))
    np.testing.assert_allclose(uv[0], [32.0, 24.0], atol=1e-9)
    assert uv[1, 1] < uv[0, 1]  # a point above the target (smaller head y) is higher up
    np.testing.assert_allclose(depth[0], np.linalg.norm(target - eye))


@pytest.mark.parametrize("eye,target,up", [((0, 0, 0), (0, 0, 0), (0, -1, 0)),
                                           ((0, -1, 0), (0, 0, 0), (0, -1, 0))])
def test_look_at_degenerate_inputs_fail_clearly(eye, target, up):
    with pytest.raises(InputError, match="look_at"):
        look_at(np.array(eye, float), np.array(target, float), up)


def test_round_table_seats_look_at_the_head_from_the_inscribed_angle():
    n, radius = 6, 0.6
    seats = round_table_seats(n, radius, 0.0, 30.0, (120, 160))
    assert len(seats) == n - 1
    for k, (K, c2h) in enumerate(seats, start=1):
        a = 2 * math.pi * k / n
        uv, depth = project_points(K, invert_rigid(c2h), np.zeros((1, 3)))
        np.testing.assert_allclose(uv[0], [80.0, 60.0], atol=1e-9)
        np.testing.assert_allclose(depth[0], 2 * radius * math.sin(a / 2), atol=1e-12)
        view = math.degrees(math.atan2(c2h[0, 3], -c2h[2, 3]))  # seat direction from the face
        assert view == pytest.approx(math.degrees((math.pi - a) / 2), abs=1e-9)
    np.testing.assert_allclose(seats[2][1][:3, :3], np.eye(3), atol=1e-12)  # opposite: frontal


@pytest.mark.parametrize("bad", [np.zeros((2, 3)), np.full((3, 3), np.nan)])
def test_bad_intrinsics_raise_input_errors(bad):
    _, c2h = _camera()
    with pytest.raises(InputError, match="K"):
        pixel_rays(bad, c2h, 4, 4)


def test_points_behind_the_camera_do_not_project():
    uv, depth = project_points(np.eye(3), np.eye(4), np.array([[0.0, 0.0, -1.0]]))
    assert depth[0] < 0 and np.isnan(uv).all()


def test_the_page_the_video_tracks_and_bench_sit_at_one_table():
    """Issue 31: the browser page's seat cameras are the video path's (and bench's) for a
    table that is not the default one -- every producer reads the resolved ``render.*``."""
    from framework.inference.frame_profile import seat_views
    from framework.inference.live import stream_seats
    from framework.inference.web.server import page_cameras
    from tests.conftest import compose

    render = compose(["render.fov=40", "render.table_radius=0.8", "render.seat_height=0.05",
                      "render.seats=5"]).render
    names, size = ["alice", "bob", "carol"], 48
    page = page_cameras(names, render, size)
    video = stream_seats(render, [1, 2, 3], size)
    bench = seat_views(render, 0, size, "cpu")
    default = round_table_seats(6, 0.6, 0.0, 30.0, (size, size))
    for k, name in enumerate(names):
        K, c2h = video[k]
        np.testing.assert_allclose(page[name]["K"], K)
        np.testing.assert_allclose(page[name]["camToHead"], c2h)
        np.testing.assert_allclose(bench[k].K.numpy(), K, rtol=1e-6)
        np.testing.assert_allclose(bench[k].camera_to_head.numpy(), c2h, atol=1e-6)
    assert len(bench) == 4 and not np.allclose(video[0][0], default[0][0])
    assert np.linalg.norm(video[1][1][:3, 3] - [0.0, 0.0, -0.8]) == pytest.approx(
        math.hypot(0.8, 0.05))
