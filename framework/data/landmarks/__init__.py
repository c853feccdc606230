"""Face landmark sources: MediaPipe FaceLandmarker (real faces, via LiteRT) and the synthetic
head's ground truth. Both return :class:`LandmarkResult` per frame."""

from framework.data.landmarks.base import (LandmarkLayout, LandmarkResult, LandmarkSource,
                                           LandmarkTrack, smooth_tracks)

__all__ = ["LandmarkLayout", "LandmarkResult", "LandmarkSource", "LandmarkTrack", "smooth_tracks"]
