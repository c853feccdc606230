"""Tiny analytic scenes written as real datasets, for fast training tests.

A sphere of radius 0.1 m at the head-frame origin, coloured by its normal, seen by cameras on an
arc (ray-sphere intersection in closed form: no renderer needed), with a 2-D "expression" code
per frame. Rigid: the codes do not change the scene.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from framework.data.dataset import FrameRecord, write_dataset
from framework.geometry.cameras import intrinsics_from_fov, look_at

RADIUS = 0.1


def sphere_dataset(path: Path, size: int = 24, frames: int = 10, val: int = 2) -> Path:
    K = intrinsics_from_fov(30.0, size, size)
    records = []
    for i in range(frames):
        a = np.radians(-40 + 80 * i / (frames - 1))
        c2h = look_at(np.array([0.6 * np.sin(a), 0.0, -0.6 * np.cos(a)]), np.zeros(3))
        v, u = np.mgrid[0:size, 0:size] + 0.5
        d = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ c2h[:3, :3].T
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        o = c2h[:3, 3]
        b = d @ o
        disc = b * b - (o @ o - RADIUS ** 2)
        hit = disc > 0
        normal = (o + (-b - np.sqrt(np.maximum(disc, 0)))[..., None] * d) / RADIUS
        image = np.where(hit[..., None], 0.5 + 0.5 * normal, 0.0)
        records.append(FrameRecord(
            id=i, image=(image * 255).round().astype(np.uint8), mask=hit.astype(np.uint8) * 255,
            camera_to_head=c2h, intrinsics=K, expression=np.array([np.sin(i), np.cos(i)]),
            landmarks_2d=np.zeros((3, 2)), split="val" if i % (frames // val) == frames // val - 1
            else "train"))
    return write_dataset(path, records, scene_aabb=[-0.15] * 3 + [0.15] * 3,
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
