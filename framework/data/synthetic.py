"""``data=synthetic``: a talking-head clip rendered from a procedural head, with ground truth.

The head (``framework/data/synthetic_head.py``) moves smoothly in front of a fixed virtual
webcam (yaw, pitch, roll, translation) while it talks (jaw), smiles, blinks and raises its
brows. Every frame comes with the truth the capture pipeline estimates: head pose, expression
parameters, 3-D landmarks and their projections, the foreground mask, and renders from any
other camera (``render_view``, used for the round-table seats' novel-view evaluation).
Deterministic for a given config (the seed drives texture, motion and landmark noise).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from framework.data.schema import DataConfig, data_schema
from framework.core.errors import ConfigError, InputError
from framework.core.ranges import above, at_least, check_ranges, colour, within


@data_schema("synthetic")
@dataclass
class SyntheticConfig(DataConfig):
    """The synthetic clip: webcam, motion ranges, landmark noise, round-table seats."""

    name: str = "synthetic"
    #: frames of the generated clip.
    num_frames: int = 120
    #: the webcam image's width, pixels.
    width: int = 320
    #: the webcam image's height, pixels.
    height: int = 240
    #: the clip's frame rate (the stream's arrival clock).
    fps: float = 30.0
    #: the webcam's horizontal field of view, degrees.
    fov: float = 55.0
    #: the head's mean distance from the webcam, metres.
    distance: float = 0.5
    #: the head's shape and the motion's random draw.
    seed: int = 0
    #: peak head yaw over the clip, degrees.
    yaw_range: float = 40.0
    #: peak pitch, degrees.
    pitch_range: float = 20.0
    #: peak roll, degrees.
    roll_range: float = 5.0
    #: peak head translation, metres.
    translation_range: float = 0.03
    #: std of the Gaussian noise on the synthetic landmark source's 2-D points (pixels).
    landmark_noise_px: float = 0.0
    #: the webcam image's background colour (RGB in [0, 1]).
    background: List[float] = field(default_factory=lambda: [0.35, 0.42, 0.48])
    #: seats of the round table the ground-truth novel views are rendered from.
    seats: int = 6
    #: that table's radius, metres.
    seat_radius: float = 0.6
    #: that table's seat cameras' horizontal field of view, degrees.
    seat_fov: float = 25.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.codes != "fit":
            raise ConfigError("data.codes=blendshapes needs MediaPipe's scores of a real clip "
                              "(data=video); the synthetic head has fitted codes only")
        check_ranges("data", self, num_frames=at_least(1), width=within(16, 4096),
                     height=within(16, 4096), fps=above(0), fov=within(5.0, 120.0),
                     distance=within(0.25, 5.0), yaw_range=within(0.0, 80.0),
                     pitch_range=within(0.0, 45.0), roll_range=within(0.0, 45.0),
                     translation_range=within(0.0, 0.2), landmark_noise_px=within(0.0, 50.0),
                     background=colour(), seats=within(2, 64), seat_radius=within(0.2, 5.0),
                     seat_fov=within(5.0, 120.0))


def _smooth_signal(rng: np.random.Generator, t: np.ndarray, cycles: Tuple[float, float]
                   ) -> np.ndarray:
    """A smooth signal in [-1, 1] over ``t`` in [0, 1]: two sinusoids of random phase with
    ``cycles`` full periods (low, high) over the clip, scaled to peak at 1."""
    f1, f2 = rng.uniform(*cycles, size=2)
    p1, p2 = rng.uniform(0.0, 2 * np.pi, size=2)
    s = 0.7 * np.sin(2 * np.pi * f1 * t + p1) + 0.3 * np.sin(2 * np.pi * f2 * t + p2)
    peak = np.abs(s).max()
    return s / peak if peak > 0 else s


def motion(cfg: SyntheticConfig) -> Tuple[np.ndarray, np.ndarray]:
    """Per-frame ``(head_to_camera [F, 4, 4], expression [F, 4])`` for the clip."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng([cfg.seed, 1])
    F = cfg.num_frames
    seconds = F / cfg.fps
    t = np.linspace(0.0, 1.0, F)
    slow = (0.6, 1.4)  # head motion: about one sweep per clip
    yaw = cfg.yaw_range * _smooth_signal(rng, t, slow)
    pitch = cfg.pitch_range * _smooth_signal(rng, t, slow)
    roll = cfg.roll_range * _smooth_signal(rng, t, slow)
    trans = cfg.translation_range * np.stack([_smooth_signal(rng, t, slow) for _ in range(3)], 1)
    R = Rotation.from_euler("YXZ", np.stack([yaw, pitch, roll], 1), degrees=True).as_matrix()
    T = np.tile(np.eye(4), (F, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = trans + np.array([0.0, 0.0, cfg.distance])
    # expressions: talking (2-4 Hz), slower smile and brow, blinks every few seconds
    talk = (max(1.0, 2.0 * seconds), max(1.5, 4.0 * seconds))
    jaw = np.clip(0.55 + 0.6 * _smooth_signal(rng, t, talk), 0.0, 1.0) ** 1.5
    smile = np.clip(0.5 + 0.7 * _smooth_signal(rng, t, (0.5, 1.5)), 0.0, 1.0)
    brow = np.clip(0.45 + 0.7 * _smooth_signal(rng, t, (0.7, 2.0)), 0.0, 1.0)
    n_blinks = max(1, int(round(seconds / 1.5)))
    centres = (np.arange(n_blinks) + rng.uniform(0.2, 0.8, n_blinks)) / n_blinks * (F - 1)
    width = max(1.0, 0.06 * cfg.fps)  # a blink lasts about 0.2 s
    frames = np.arange(F)[:, None]
    blink = np.clip(np.exp(-0.5 * ((frames - centres) / width) ** 2).sum(1), 0.0, 1.0)
    return T, np.stack([jaw, smile, blink, brow], 1)


@dataclass
class SyntheticClip:
    """A rendered clip and its ground truth (webcam frames; head frame per docs/capture.md)."""

    config: SyntheticConfig
    images: np.ndarray  # [F, H, W, 3] uint8 RGB
    masks: np.ndarray  # [F, H, W] bool
    head_to_camera: np.ndarray  # [F, 4, 4]
    expression: np.ndarray  # [F, 4] (jaw, smile, blink, brow) in [0, 1]
    landmarks_3d: np.ndarray  # [F, L, 3] head frame
    landmarks_2d: np.ndarray  # [F, L, 2] exact projections, webcam pixels
    observed_landmarks_2d: np.ndarray  # [F, L, 2] with landmark_noise_px noise
    landmark_visible: np.ndarray  # [F, L] bool: not hidden by the head itself
    intrinsics: np.ndarray  # [3, 3] webcam
    scene_aabb: np.ndarray  # [6] head-frame box around head, hair, ears, neck
    head: object  # the SyntheticHead (render_view draws with it)

    @property
    def landmark_set(self):
        return self.head.landmark_set

    @property
    def expression_names(self) -> Tuple[str, ...]:
        from framework.data.synthetic_head import EXPRESSIONS

        return EXPRESSIONS

    def __len__(self) -> int:
        return len(self.images)

    def render_view(self, frame_index: int, K: np.ndarray, camera_to_head: np.ndarray,
                    size: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
        """Frame ``frame_index``'s head seen by another camera: ``(rgb uint8, mask bool)``;
        ``size`` is ``(H, W)``."""
        from framework.data.raycast import render_mesh

        if not 0 <= frame_index < len(self):
            raise InputError(f"render_view: frame {frame_index} is outside the clip "
                             f"(0..{len(self) - 1})")
        mesh = self.head.mesh(self.expression[frame_index])
        return render_mesh(mesh, K, camera_to_head, size, self.config.background)

    def seat_cameras(self, image_size: Tuple[int, int]) -> List[Tuple[np.ndarray, np.ndarray]]:
        """``(K, camera_to_head)`` of the round table's other seats, looking at the head."""
        from framework.geometry.cameras import round_table_seats

        return round_table_seats(self.config.seats, self.config.seat_radius, 0.0,
                                 self.config.seat_fov, image_size)


def generate_clip(cfg: SyntheticConfig) -> SyntheticClip:
    """Render the clip ``cfg`` describes (about 0.1 s per 320x240 frame on one CPU core)."""
    from framework.data.raycast import Raycaster, render_mesh, visible
    from framework.data.synthetic_head import SyntheticHead
    from framework.geometry.cameras import intrinsics_from_fov, project_points
    from framework.geometry.rigid import invert_rigid

    if not isinstance(cfg, SyntheticConfig):
        raise ConfigError(f"generate_clip needs a SyntheticConfig, got {type(cfg).__name__}")
    head = SyntheticHead(cfg.seed)
    K = intrinsics_from_fov(cfg.fov, cfg.width, cfg.height)
    head_to_camera, expression = motion(cfg)
    F, L = cfg.num_frames, head.landmark_set.count
    images = np.empty((F, cfg.height, cfg.width, 3), np.uint8)
    masks = np.empty((F, cfg.height, cfg.width), bool)
    lm3 = np.empty((F, L, 3))
    vis = np.empty((F, L), bool)
    caster = Raycaster()
    for f in range(F):
        mesh = head.mesh(expression[f])
        camera_to_head = invert_rigid(head_to_camera[f])
        images[f], masks[f] = render_mesh(mesh, K, camera_to_head, (cfg.height, cfg.width),
                                     cfg.background, caster)
        lm3[f] = head.landmarks(expression[f])
        vis[f] = visible(mesh, camera_to_head[:3, 3], lm3[f], caster)
    lm2, depth = project_points(K, head_to_camera, lm3)
    if not (depth > 0).all():
        raise ConfigError("synthetic clip: the head came behind the webcam; reduce "
                          "data.translation_range or increase data.distance")
    noise = np.random.default_rng([cfg.seed, 2]).normal(0.0, cfg.landmark_noise_px, lm2.shape)
    return SyntheticClip(config=cfg, images=images, masks=masks, head_to_camera=head_to_camera,
                         expression=expression, landmarks_3d=lm3, landmarks_2d=lm2,
                         observed_landmarks_2d=lm2 + noise, landmark_visible=vis,
                         intrinsics=K, scene_aabb=head.scene_aabb(), head=head)
