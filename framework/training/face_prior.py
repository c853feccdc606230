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

The same surface is a prior where the webcam never looked (``train.face_prior_seats``): each
training frame's camera turned about the head's vertical axis to the seats' angles sees the
frame's face model too, so rays from there that hit it get the same loss -- geometry only, no
colour (nothing was photographed from there). A wall of density that renders the webcam's view
lies in front of the face as a seat sees it, and this loss removes it.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

#: the layout whose landmarks are the vertices of a mesh we can ray-cast
MESH_LAYOUT = "mediapipe-478"


def turned_cameras(cameras: np.ndarray, yaw_deg: float) -> np.ndarray:
    """``cameras [F, 4, 4]`` (camera to head) turned by ``yaw_deg`` about the head frame's
    vertical axis (y) through its origin, as a seat of the round table sees the head."""
    from scipy.spatial.transform import Rotation

    from framework.geometry.rigid import make_rigid

    turn = make_rigid(Rotation.from_euler("y", yaw_deg, degrees=True).as_matrix(), np.zeros(3))
    return turn @ cameras


def face_depth_maps(dataset, split: str = "train", cameras: Optional[np.ndarray] = None
                    ) -> Optional[np.ndarray]:
    """``[F, H, W]`` distance along each pixel's ray to the frame's fitted face surface (NaN
    where the ray misses it), seen from the frames' own cameras or from ``cameras [F, 4, 4]``;
    None when the dataset's face model has no mesh."""
    from framework.data.face_model import FaceModel
    from framework.data.landmarks.mediapipe import packaged_face_triangles
    from framework.data.raycast import intersector
    from framework.geometry.cameras import pixel_rays

    if dataset.face_model_path is None:
        return None
    model = FaceModel.load(dataset.face_model_path)
    if model.layout != MESH_LAYOUT:
        return None
    triangles = packaged_face_triangles()
    intrinsics = dataset.intrinsics(split)
    cameras = dataset.cameras(split) if cameras is None else cameras
    codes = dataset.expressions(split)
    H, W = dataset.image_size
    maps = np.full((len(cameras), H, W), np.nan, np.float32)
    for f, (c2h, K, code) in enumerate(zip(cameras, intrinsics, codes)):
        vertices = model.shape(code)[:468]
        rays = pixel_rays(torch.as_tensor(K, dtype=torch.float64),
                          torch.as_tensor(c2h, dtype=torch.float64), H, W)
        o, d = rays.origins.numpy(), rays.directions.numpy()
        _, idx, loc = intersector(vertices, triangles).intersects_id(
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


class SeatDepthViews:
    """Whole views for a rasterised field: each train frame's camera turned to ``yaws``
    (degrees) with its depth map to the frame's face model -- ``cameras [F, V, 4, 4]``,
    ``depth [F, V, H, W]`` (NaN where the view misses the model)."""

    def __init__(self, dataset, yaws, device):
        cameras = dataset.cameras("train")
        turned = np.stack([turned_cameras(cameras, yaw) for yaw in yaws], 1)  # [F, V, 4, 4]
        maps = np.stack([face_depth_maps(dataset, "train", turned[:, v])
                         for v in range(len(yaws))], 1)  # [F, V, H, W]
        self.views = len(yaws)
        self.cameras = torch.as_tensor(turned, dtype=torch.float32, device=device)
        self.depth = torch.from_numpy(maps).to(device)


def face_surface_loss(depth: torch.Tensor, opacity: torch.Tensor, target: torch.Tensor,
                      tolerance: float) -> torch.Tensor:
    """A rasterised view's face-surface prior: where ``target [H, W]`` (the face model's
    distance, NaN off it) is finite, the rendered expected ``depth`` within ``tolerance`` of
    it (``(max(|d - D| - tol, 0) / tol)^2``) and the ``opacity`` at 1 (the face is a solid
    surface there); 0 where the view misses the model."""
    on = torch.isfinite(target)
    if not bool(on.any()):
        return depth.new_zeros(())
    miss = (depth[on] - target[on]).abs()
    return (torch.relu(miss - tolerance) / tolerance).pow(2).mean() + \
        (1.0 - opacity[on]).pow(2).mean()


class SeatDepthRays:
    """Rays from the training frames' cameras turned to ``yaws`` (degrees) that hit the frame's
    face model, with the depth of the hit: the face-surface prior at the other seats.

    ``sample(n, frames)`` draws ``n`` of them from the given train frames (a batch's: few
    distinct codes per step, as the ``RayBatcher`` keeps them); ``None`` where those frames'
    turned views miss the face model entirely.
    """

    def __init__(self, dataset, yaws, codes: torch.Tensor, aabb: torch.Tensor, seed: int):
        cameras, intrinsics = dataset.cameras("train"), dataset.intrinsics("train")
        turned = np.stack([turned_cameras(cameras, yaw) for yaw in yaws], 1)  # [F, V, 4, 4]
        maps = np.stack([face_depth_maps(dataset, "train", turned[:, v])
                         for v in range(len(yaws))], 1)  # [F, V, H, W]
        F_, V, H, W = maps.shape
        self.height, self.width, self.views = H, W, V
        flat = torch.from_numpy(np.isfinite(maps).reshape(F_, -1))
        self.hits = torch.nonzero(flat)[:, 1]  # (view, pixel) ids, grouped by frame
        self.count = flat.sum(dim=1)
        self.offset = torch.cumsum(self.count, 0) - self.count
        device = aabb.device
        self.depth = torch.from_numpy(maps.reshape(F_, -1)).to(device)
        self.cameras = torch.as_tensor(turned, dtype=torch.float32, device=device)
        self.intrinsics = torch.as_tensor(intrinsics, dtype=torch.float32, device=device)
        self.codes, self.aabb = codes, aabb
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self, n: int, frames: torch.Tensor):
        """``(rays, codes [n, C], depth [n])`` from ``frames`` (train ids), or None."""
        from framework.geometry.cameras import pixel_rays

        frames = frames.cpu()[self.count[frames.cpu()] > 0]
        if len(frames) == 0:
            return None
        g = self.generator
        frame = frames[torch.randint(len(frames), (n,), generator=g)]
        pick = self.offset[frame] + (torch.rand(n, generator=g) * self.count[frame]).long() \
            .clamp(max=self.count[frame] - 1)
        hit = self.hits[pick]
        view, pixel = hit // (self.height * self.width), hit % (self.height * self.width)
        rays = pixel_rays(self.intrinsics[frame], self.cameras[frame, view], self.height,
                          self.width, pixels=torch.stack([pixel % self.width,
                                                          pixel // self.width], 1),
                          aabb=self.aabb)
        return rays, self.codes[frame], self.depth[frame, hit]
