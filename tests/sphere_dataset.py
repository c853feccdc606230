"""A tiny dataset with exact answers: an analytic sphere seen from an arc of cameras.

The sphere (radius ``RADIUS`` at the origin, coloured by its normal) fills a known share of the
scene box; the face model's landmarks lie on it, ``MOVING`` of them moved by expression 0 only
(amplitude ``AMPLITUDE_M`` per unit code), expression 1 barely varies and expression 2 never does,
so what ``task=analyze`` should find is known in advance. Writing it takes well under a second.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from framework.data.dataset import FrameRecord, write_dataset
from framework.data.face_model import FaceModel
from framework.geometry.cameras import intrinsics_from_fov, look_at, project_points
from framework.geometry.rigid import invert_rigid

RADIUS = 0.1
BOX = [-0.15] * 3 + [0.15] * 3
LANDMARKS = 40
MOVING = 10  # landmarks 0..9 move with expression 0
AMPLITUDE_M = 0.004  # their displacement per unit of expression 0, metres


def face_model() -> FaceModel:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(LANDMARKS, 3))
    mean = RADIUS * d / np.linalg.norm(d, axis=1, keepdims=True)
    basis = np.zeros((3, LANDMARKS, 3))
    basis[0, :MOVING, 1] = AMPLITUDE_M  # a "jaw": straight down
    basis[1, MOVING:MOVING + 2, 0] = AMPLITUDE_M
    basis[2, MOVING + 2:MOVING + 4, 2] = AMPLITUDE_M
    return FaceModel(mean=mean, expression_basis=basis, stable=np.arange(MOVING, LANDMARKS),
                     layout="sphere")


def codes(n: int) -> np.ndarray:
    """Expression 0 spans [-1, 1]; expression 1 varies by 1e-4; expression 2 is constant."""
    k = np.arange(n)
    return np.stack([np.sin(k * 1.3), 1e-4 * np.cos(k), np.full(n, 0.5)], 1)


def render_sphere(K: np.ndarray, c2h: np.ndarray, size: int):
    v, u = np.mgrid[0:size, 0:size] + 0.5
    d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ c2h[:3, :3].T
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = c2h[:3, 3]
    b = d @ o
    disc = b * b - (o @ o - RADIUS ** 2)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0))
    normal = (o + t[..., None] * d) / RADIUS
    image = np.where(hit[..., None], 0.5 + 0.5 * normal, 0.0)
    return (image * 255 + 0.5).astype(np.uint8), hit.astype(np.uint8) * 255


def write_sphere_dataset(path: "str | Path", size: int = 16, frames: int = 8,
                         arc_degrees: float = 80.0) -> Path:
    """Cameras on an arc of ``arc_degrees`` (360: all around) at 0.6 m; every 4th frame is
    held out."""
    path = Path(path)
    model = face_model()
    model_file = path.parent / f"{path.name}_face_model.npz"
    model.save(model_file)
    K = intrinsics_from_fov(30.0, size, size)
    records = []
    full = arc_degrees >= 360
    for i, code in enumerate(codes(frames)):
        a = np.radians(-arc_degrees / 2 + arc_degrees * i / (frames if full else frames - 1))
        c2h = look_at(np.array([0.6 * np.sin(a), 0.0, -0.6 * np.cos(a)]), np.zeros(3))
        image, mask = render_sphere(K, c2h, size)
        lm, _ = project_points(K, invert_rigid(c2h), model.shape(code))
        records.append(FrameRecord(id=i, image=image, mask=mask, camera_to_head=c2h,
                                   intrinsics=K, expression=code, landmarks_2d=lm,
                                   split="val" if i % 4 == 3 else "train"))
    return write_dataset(path, records, scene_aabb=BOX, face_model=model_file,
                         provenance={"source": "analytic sphere", "config": {}})


#: Overrides for a model that trains in seconds on the sphere.
TINY_MODEL = [
    "deformer=none", "encoder.num_levels=4", "encoder.log2_table_size=12",
    "encoder.base_resolution=8", "encoder.max_resolution=64", "sampler.resolution=32",
    "sampler.num_steps=64", "sampler.warmup_steps=8", "sampler.update_every=8",
    "field.hidden_dim=32", "field.color_hidden_dim=32", "train.batch_rays=256",
    "train.lr=0.02", "train.log_every=50", "train.val_every=1000", "train.checkpoint_every=1000",
    "train.max_seconds=0",
]


def make_cfg(dataset, out: Path, *extra: str):
    """The train config of ``TINY_MODEL`` on ``dataset``, checkpointing to ``out``."""
    from omegaconf import open_dict

    from tests.conftest import compose

    cfg = compose(["task=train", *TINY_MODEL, *extra])
    with open_dict(cfg):
        cfg.train.dataset = str(dataset.root)
        cfg.train.checkpoint = str(out / "checkpoint.pt")
    return cfg
