"""The fitted face model as a prior where one webcam cannot tell depth (issue 19).

From a near-frontal clip every training ray sees the face head-on, so a density smeared along
the ray (a "wall") renders the webcam's view perfectly and the other seats' views badly. The
face model fitted to each frame (its landmarks are MediaPipe's canonical mesh's vertices) is a
surface in the head frame that agrees with the frame's camera. Each training frame's depth to
that surface is ray-cast once (Embree via trimesh); then, for rays that hit it, the loss

    sum_i w_i * (max(|t_i - D| - tol, 0) / tol)^2

puts the ray's weight mass within ``tol`` of the surface's depth ``D`` (DS-NeRF's depth
supervision, robust to the model's few-mm error). Rays off the face (hair, ears, neck) and
clips whose landmark layout has no mesh get no prior.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

#: the layout whose landmarks are the vertices of a mesh we can ray-cast
MESH_LAYOUT = "mediapipe-478"


def face_depth_maps(dataset, split: str = "train") -> Optional[np.ndarray]:
    """``[F, H, W]`` distance along each pixel's ray to the frame's fitted face surface (NaN
    where the ray misses it); None when the dataset's face model has no mesh."""
    from framework.data.face_model import FaceModel
    from framework.data.landmarks.mediapipe import packaged_face_triangles
    from framework.data.raycast import _intersector
    from framework.geometry.cameras import pixel_rays

    if dataset.face_model_path is None:
        return None
    model = FaceModel.load(dataset.face_model_path)
    if model.layout != MESH_LAYOUT:
        return None
    triangles = packaged_face_triangles()
    cameras, intrinsics = dataset.cameras(split), dataset.intrinsics(split)
    codes = dataset.expressions(split)
    H, W = dataset.image_size
    maps = np.full((len(cameras), H, W), np.nan, np.float32)
    for f, (c2h, K, code) in enumerate(zip(cameras, intrinsics, codes)):
        vertices = model.shape(code)[:468]
        rays = pixel_rays(torch.as_tensor(K, dtype=torch.float64),
                          torch.as_tensor(c2h, dtype=torch.float64), H, W)
        o, d = rays.origins.numpy(), rays.directions.numpy()
        _, idx, loc = _intersector(vertices, triangles).intersects_id(
            o, d, multiple_hits=False, return_locations=True)
        t = np.einsum("ij,ij->i", loc - o[idx], d[idx])
        flat = maps[f].reshape(-1)
        flat[idx] = t
    return maps


def face_depth_loss(weights: torch.Tensor, t_mid: torch.Tensor, ray_indices: torch.Tensor,
                    target: torch.Tensor, tolerance: float) -> torch.Tensor:
    """Mean over the rays with a finite ``target [R]`` of the weight mass farther than
    ``tolerance`` from it (see the module docstring); 0 when no ray has one."""
    depth = target[ray_indices]
    valid = torch.isfinite(depth)
    n = int(torch.isfinite(target).sum())
    if n == 0:
        return weights.new_zeros(())
    excess = ((t_mid[valid] - depth[valid]).abs() - tolerance).clamp(min=0) / tolerance
    return (weights[valid] * excess ** 2).sum() / n
