"""The synthetic head's landmark source: ground-truth projections with the clip's pixel noise.

It plays MediaPipe's part for ``data=synthetic``, so both pose estimators run on it unchanged:
2-D landmarks (``clip.observed_landmarks_2d``, noise per ``data.landmark_noise_px``), 3-D
landmarks in the camera frame (the noisy 2-D points lifted to their true depth -- the analogue
of MediaPipe's relative depth) and a layout whose reference is the head's true neutral face, so
a face model built from the clip lives in the true head frame.
"""

from __future__ import annotations

import numpy as np

from framework.data.landmarks.base import LandmarkLayout, LandmarkTrack


class SyntheticLandmarks:
    """``SyntheticLandmarks(clip).track()`` -> the clip's :class:`LandmarkTrack`."""

    def __init__(self, clip):
        self.clip = clip
        head = clip.head
        neutral = head.landmarks(np.zeros(len(clip.expression_names)))
        self.layout = LandmarkLayout(clip.landmark_set.name, neutral, clip.landmark_set.stable)

    def track(self) -> LandmarkTrack:
        clip = self.clip
        uv = np.asarray(clip.observed_landmarks_2d, np.float64)
        cam = np.einsum("fab,flb->fla", clip.head_to_camera[:, :3, :3], clip.landmarks_3d) \
            + clip.head_to_camera[:, None, :3, 3]
        rays = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1) @ \
            np.linalg.inv(clip.intrinsics).T
        F = len(uv)
        return LandmarkTrack(np.arange(F), uv, np.ones(F), tuple(clip.images.shape[1:3]),
                             self.layout, points_3d=rays * cam[..., 2:3])
