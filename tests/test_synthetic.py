"""The synthetic talking head: real deformations, landmarks on the surface, exact ground truth."""

import numpy as np
import pytest
from omegaconf import OmegaConf
from scipy.ndimage import binary_dilation

from framework.data.schema import resolve_data_config
from framework.data.raycast import Raycaster, render_mesh
from framework.data.synthetic import SyntheticConfig, generate_clip, motion
from framework.data.synthetic_head import SyntheticHead
from framework.core.errors import ConfigError, InputError
from framework.geometry.cameras import intrinsics_from_fov, look_at, project_points
from framework.geometry.rigid import invert_rigid, rotation_angle_deg

NEUTRAL = np.zeros(4)
BG = (0.35, 0.42, 0.48)


@pytest.fixture(scope="module")
def head():
    return SyntheticHead(seed=0)


@pytest.fixture(scope="module")
def clip():
    return generate_clip(SyntheticConfig(num_frames=4, width=96, height=72, seed=3,
                                         landmark_noise_px=1.0))


def _frontal(head, expression, target=(0.0, 0.0, -0.08), fov=20.0, size=64):
    K = intrinsics_from_fov(fov, size, size)
    c2h = look_at(np.asarray(target) + [0.0, 0.0, -0.5], np.asarray(target))
    return render_mesh(head.mesh(expression), K, c2h, (size, size), BG)


def test_config_is_validated_naming_the_field():
    with pytest.raises(ConfigError, match="data.yaw_range"):
        SyntheticConfig(yaw_range=120.0)
    with pytest.raises(ConfigError, match="data.val_fraction"):
        SyntheticConfig(val_fraction=1.0)
    cfg = resolve_data_config(OmegaConf.create({"name": "synthetic", "num_frames": 7}))
    assert isinstance(cfg, SyntheticConfig) and cfg.num_frames == 7
    with pytest.raises(ConfigError, match="num_frame"):
        resolve_data_config(OmegaConf.create({"name": "synthetic", "num_frame": 7}))
    with pytest.raises(ConfigError, match="unknown data source 'synthetc'"):
        resolve_data_config({"name": "synthetc"})


def test_landmark_set_has_named_groups(head):
    lms = head.landmark_set
    assert 50 <= lms.count <= 70
    stable = {lms.names[i] for i in lms.stable}
    assert {"forehead_centre", "nose_bridge_top", "temple_left", "ear_top_right"} <= stable
    assert not stable & {lms.names[i] for i in lms.indices("mouth")}
    assert lms.index("chin") in lms.indices("jaw")


def test_stable_landmarks_do_not_move_with_expression(head):
    rng = np.random.default_rng(0)
    rest = head.landmarks(NEUTRAL)
    for e in rng.uniform(0.0, 1.0, size=(5, 4)):
        np.testing.assert_array_equal(head.landmarks(e)[head.landmark_set.stable],
                                      rest[head.landmark_set.stable])


def test_expressions_move_their_landmarks(head):
    lms = head.landmark_set
    rest = head.landmarks(NEUTRAL)

    def moved(e, name):
        return head.landmarks(e)[lms.index(name)] - rest[lms.index(name)]

    assert moved([1, 0, 0, 0], "lower_lip_mid")[1] > 0.01  # the jaw opens > 1 cm
    assert np.abs(moved([1, 0, 0, 0], "upper_lip_mid")).max() == 0.0
    assert moved([0, 1, 0, 0], "mouth_corner_left")[1] < -0.004  # corners go up
    assert moved([0, 1, 0, 0], "mouth_corner_left")[0] > 0.003  # and out
    assert moved([0, 0, 0, 1], "brow_mid_right")[1] < -0.005  # brows go up
    for e, gap in (([0, 0, 0, 0], 0.007), ([0, 0, 1, 0], None)):
        lm = head.landmarks(e)
        d = np.linalg.norm(lm[lms.index("eye_upper_mid_left")] - lm[lms.index("eye_lower_mid_left")])
        assert d > gap if gap else d < 1e-6  # a blink closes the eye


def test_landmarks_lie_on_the_rendered_surface(head):
    from trimesh import Trimesh
    from trimesh.proximity import closest_point

    for e in (NEUTRAL, [1.0, 0.5, 0.5, 1.0], [0.3, 1.0, 1.0, 0.0]):
        mesh = head.mesh(e)
        _, dist, _ = closest_point(Trimesh(mesh.vertices, mesh.faces, process=False),
                                   head.landmarks(e))
        assert dist.max() < 1.5e-3


def test_jaw_opening_shows_a_dark_mouth(head):
    def dark_pixels(jaw):
        rgb, _ = _frontal(head, [jaw, 0, 0, 0], target=(0.0, 0.075, -0.09), fov=6.0)
        return int((rgb[..., 1] < 20).sum())  # the mouth's inside; shadowed lips are > 25

    assert dark_pixels(0.0) < 5
    assert dark_pixels(1.0) > 200


def test_blink_hides_the_eyeball(head):
    def eye_pixels(blink):
        rgb, _ = _frontal(head, [0, 0, blink, 0], target=(0.031, 0.0, -0.08), fov=5.0)
        rgb = rgb.astype(float)
        white = (rgb.min(-1) > 200)
        iris = rgb[..., 2] > rgb[..., 0] + 20  # bluish iris; skin is red-dominant
        return int((white | iris).sum())

    assert eye_pixels(0.0) > 100
    assert eye_pixels(1.0) == 0


def test_head_fits_its_scene_box_for_extreme_expressions(head):
    box = head.scene_aabb()
    for e in ([1, 1, 1, 1], NEUTRAL, [1, 0, 0, 0]):
        v = head.mesh(e).vertices
        assert (v >= box[:3]).all() and (v <= box[3:]).all()


def test_clip_is_deterministic(clip):
    again = generate_clip(clip.config)
    np.testing.assert_array_equal(again.images, clip.images)
    np.testing.assert_array_equal(again.observed_landmarks_2d, clip.observed_landmarks_2d)
    other = generate_clip(SyntheticConfig(num_frames=1, width=96, height=72, seed=4))
    assert not np.array_equal(other.images[0], clip.images[0])


def test_clip_ground_truth_is_consistent(clip):
    F, L = len(clip), clip.landmark_set.count
    assert clip.images.shape == (F, 72, 96, 3) and clip.masks.shape == (F, 72, 96)
    uv, depth = project_points(clip.intrinsics, clip.head_to_camera, clip.landmarks_3d)
    np.testing.assert_allclose(uv, clip.landmarks_2d)
    noise = clip.observed_landmarks_2d - clip.landmarks_2d
    assert 0.8 < noise.std() < 1.2
    # visible landmarks fall on the foreground; the background is exactly the background colour
    f, i = np.nonzero(clip.landmark_visible)
    cols, rows = np.floor(clip.landmarks_2d[f, i]).astype(int).T
    inside = (cols >= 0) & (cols < 96) & (rows >= 0) & (rows < 72)
    grown = binary_dilation(clip.masks, structure=np.ones((1, 3, 3)))  # contour points: 1 px
    assert grown[f[inside], rows[inside], cols[inside]].all()
    assert (clip.images[~clip.masks] == np.round(np.array(BG) * 255)).all()
    assert clip.landmark_visible.shape == (F, L)


def test_render_view_from_the_webcam_reproduces_the_frame(clip):
    K, h2c = clip.intrinsics, clip.head_to_camera[2]
    rgb, mask = clip.render_view(2, K, invert_rigid(h2c), (72, 96))
    np.testing.assert_array_equal(rgb, clip.images[2])
    np.testing.assert_array_equal(mask, clip.masks[2])
    with pytest.raises(InputError, match="outside the clip"):
        clip.render_view(9, K, invert_rigid(h2c), (72, 96))


def test_seat_views_see_the_head_centred(clip):
    for K, c2h in clip.seat_cameras((48, 48)):
        _, mask = clip.render_view(0, K, c2h, (48, 48))
        rows, cols = np.nonzero(mask)
        assert 0.05 < mask.mean() < 0.6
        assert abs(cols.mean() - 24) < 6 and abs(rows.mean() - 24) < 12


def test_motion_covers_the_ranges_smoothly():
    cfg = SyntheticConfig(num_frames=120, yaw_range=40.0, pitch_range=20.0)
    T, expression = motion(cfg)
    from scipy.spatial.transform import Rotation

    yaw, pitch, _ = Rotation.from_matrix(T[:, :3, :3]).as_euler("YXZ", degrees=True).T
    assert np.abs(yaw).max() == pytest.approx(40.0) and np.abs(pitch).max() == pytest.approx(20.0)
    steps = rotation_angle_deg(T[1:, :3, :3], T[:-1, :3, :3])
    assert steps.max() < 6.0  # smooth: a few degrees per frame at 30 fps
    assert (expression >= 0).all() and (expression <= 1).all()
    assert (expression.max(0) - expression.min(0) > 0.5).all()  # every parameter varies
    corr = np.corrcoef(expression.T)
    assert np.abs(corr[np.triu_indices(4, 1)]).max() < 0.9  # independently


def test_bad_expressions_fail_clearly(head):
    with pytest.raises(InputError, match="jaw, smile, blink, brow"):
        head.mesh([0.5, 0.5])
    with pytest.raises(InputError, match=r"in \[0, 1\]"):
        head.landmarks([0, 0, 2, 0])


def test_raycaster_reuses_the_static_bvh(head):
    caster = Raycaster()
    K = intrinsics_from_fov(30.0, 32, 32)
    c2h = look_at(np.array([0.0, 0.0, -0.5]), np.zeros(3))
    for e in (NEUTRAL, [1, 0, 0, 0]):
        render_mesh(head.mesh(e), K, c2h, (32, 32), BG, caster)
        static = caster._static
    render_mesh(head.mesh(NEUTRAL), K, c2h, (32, 32), BG, caster)
    assert caster._static is static
    fresh, _ = render_mesh(head.mesh(NEUTRAL), K, c2h, (32, 32), BG)
    np.testing.assert_array_equal(render_mesh(head.mesh(NEUTRAL), K, c2h, (32, 32), BG, caster)[0],
                                  fresh)
