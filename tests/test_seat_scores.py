"""Scoring the seats from a monocular clip (framework/inference/seat_scores.py): angles,
coverage, the extrapolation warning, held-out by angle, and the depth error at the seats
against an analytic sphere."""

import math

import numpy as np
import pytest
import torch

from framework.data.dataset import held_out_split
from framework.geometry.cameras import camera_angles, look_at, pixel_rays, round_table_seats
from framework.inference.seat_scores import (coverage, coverage_warning, extrapolated_seats,
                                             seat_depth_errors)


def _camera_at(eye):
    return look_at(np.asarray(eye, np.float64), np.zeros(3))


def test_camera_angles_follow_the_head_frame():
    yaw, pitch = camera_angles(np.stack([_camera_at([0, 0, -0.5]), _camera_at([0.5, 0, -0.5]),
                                         _camera_at([0, -0.5, -0.5])]))
    assert yaw == pytest.approx([0.0, 45.0, 0.0], abs=1e-9)
    assert pitch == pytest.approx([0.0, 0.0, 45.0], abs=1e-9)  # above the head: y is down


def test_six_seats_sit_at_plus_minus_60_30_and_0_degrees():
    seats = round_table_seats(6, 0.6, 0.0, 30.0, (224, 224))
    yaw, _ = camera_angles(np.stack([c for _, c in seats]))
    assert yaw == pytest.approx([60.0, 30.0, 0.0, -30.0, -60.0], abs=1e-9)


def test_a_frontal_clip_warns_about_the_turned_seats():
    clip = np.stack([_camera_at([0.5 * math.sin(math.radians(a)), 0,
                                 -0.5 * math.cos(math.radians(a))]) for a in (-0.3, 0.4, 1.0)])
    covered = coverage(clip)
    assert covered["coverage_yaw_deg"] == pytest.approx(1.3, abs=1e-6)
    seats = [c for _, c in round_table_seats(6, 0.6, 0.0, 30.0, (224, 224))]
    assert [k for k, _ in extrapolated_seats(covered, seats)] == [1, 2, 4, 5]
    line = coverage_warning(covered, seats)
    assert "-0.3 to +1.0 deg" in line and "1 (+60 deg)" in line and "3 (" not in line
    turning = coverage(np.stack([_camera_at([0.5 * math.sin(math.radians(a)), 0,
                                             -0.5 * math.cos(math.radians(a))])
                                 for a in (-62, 0, 62)]))
    assert coverage_warning(turning, seats) == ""


def test_held_out_by_angle_takes_the_most_turned_side():
    yaw = np.array([0, 5, -20, 30, 2, 25, -1, 40, 3, 1.0])
    labels = held_out_split(10, 0.2, yaw)
    assert [i for i, s in enumerate(labels) if s == "val"] == [3, 7]
    assert labels.count("val") == held_out_split(10, 0.2).count("val")
    mirrored = held_out_split(10, 0.2, -yaw)
    assert mirrored == labels


class _SphereRenderer:
    """A renderer of an opaque sphere (radius R at the origin), depth exact per pixel."""

    R = 0.08

    def __init__(self, offset=0.0):
        self.offset = offset

    def render_view(self, K, c2h, H, W, frame):
        rays = pixel_rays(K, c2h, H, W)
        o, d = rays.origins, rays.directions
        b = (o * d).sum(-1)
        disc = b * b - ((o * o).sum(-1) - self.R ** 2)
        hit = disc > 0
        t = -b - torch.sqrt(disc.clamp(min=0))
        return {"opacity": hit.float().reshape(H, W),
                "depth": (torch.where(hit, t, torch.zeros_like(t)) + self.offset).reshape(H, W)}


def test_seat_depth_error_is_zero_on_the_true_surface_and_sees_an_offset():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    d[:, 2] = -np.abs(d[:, 2])  # the face side (towards -z, the webcam)
    points = _SphereRenderer.R * d / np.linalg.norm(d, axis=1, keepdims=True)
    seats = round_table_seats(6, 0.6, 0.0, 30.0, (96, 96))
    exact = seat_depth_errors(_SphereRenderer(), None, points, seats, 96)
    assert max(exact) < 1.0  # mm: only the pixel's quantisation of the landmark
    off = seat_depth_errors(_SphereRenderer(offset=0.01), None, points, seats, 96)
    assert off == pytest.approx([10.0] * 5, abs=1.0)
