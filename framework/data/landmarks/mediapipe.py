"""MediaPipe FaceLandmarker on LiteRT: the bundle's three ``.tflite`` models, our own glue.

Why not the ``mediapipe`` package: it declares the non-headless ``opencv-contrib-python`` (two
packages then write one ``cv2``, and that one needs libGL), while ``ai-edge-litert`` is a clean
dependency that runs the very models inside ``face_landmarker.task`` (a zip). The glue follows
MediaPipe's graphs (``face_detector_graph.cc``, ``face_landmarks_detector_graph.cc``,
``face_blendshapes_graph.cc``):

1. BlazeFace short range on the letterboxed 128x128 image in [-1, 1]: 896 SSD anchors, sigmoid
   scores, weighted non-maximum suppression. Run only when there is no face to track.
2. A rotated square ROI, 1.5x the face box, rotated so the eyes are level (detector keypoints
   0/1, or landmarks 33/263 when tracking the previous frame's landmarks).
3. The 478-landmark model on the 256x256 ROI crop in [0, 1]; its presence score gates the face.
4. The blendshape model on 146 of the landmarks, in image pixels: 52 ARKit scores.

Coordinates out are continuous pixels (pixel centres at +0.5, see docs/capture.md); ``z`` is
MediaPipe's relative depth in the same pixel units (larger = farther from the camera).
"""

from __future__ import annotations

import io
import math
import zipfile
import zlib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Optional

import numpy as np

from framework.data.landmarks.base import LandmarkLayout, LandmarkResult, LandmarkSource
from framework.core.errors import ConfigError, InputError

DETECTOR = "face_detector.tflite"
GEOMETRY = "geometry_pipeline_metadata_landmarks.binarypb"
LANDMARKS = "face_landmarks_detector.tflite"
BLENDSHAPES = "face_blendshapes.tflite"

NUM_LANDMARKS = 478
#: landmark indices the blendshape model reads (face_blendshapes_graph.cc, kLandmarksSubsetIdxs)
BLENDSHAPE_SUBSET = np.array([
    0, 1, 4, 5, 6, 7, 8, 10, 13, 14, 17, 21, 33, 37, 39, 40, 46, 52, 53, 54, 55, 58, 61, 63,
    65, 66, 67, 70, 78, 80, 81, 82, 84, 87, 88, 91, 93, 95, 103, 105, 107, 109, 127, 132, 133,
    136, 144, 145, 146, 148, 149, 150, 152, 153, 154, 155, 157, 158, 159, 160, 161, 162, 163,
    168, 172, 173, 176, 178, 181, 185, 191, 195, 197, 234, 246, 249, 251, 263, 267, 269, 270,
    276, 282, 283, 284, 285, 288, 291, 293, 295, 296, 297, 300, 308, 310, 311, 312, 314, 317,
    318, 321, 323, 324, 332, 334, 336, 338, 356, 361, 362, 365, 373, 374, 375, 377, 378, 379,
    380, 381, 382, 384, 385, 386, 387, 388, 389, 390, 397, 398, 400, 402, 405, 409, 415, 454,
    466, 468, 469, 470, 471, 472, 473, 474, 475, 476, 477])
BLENDSHAPE_NAMES = (
    "_neutral", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft",
    "eyeBlinkRight", "eyeLookDownLeft", "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight",
    "eyeLookOutLeft", "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight", "eyeSquintLeft",
    "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen",
    "jawRight", "mouthClose", "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthFunnel", "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthPressLeft", "mouthPressRight", "mouthPucker", "mouthRight", "mouthRollLower",
    "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmileLeft", "mouthSmileRight",
    "mouthStretchLeft", "mouthStretchRight", "mouthUpperUpLeft", "mouthUpperUpRight",
    "noseSneerLeft", "noseSneerRight")

LAYOUT = "mediapipe-478"
#: head-frame depth of the nose tip (landmark 4): places the origin at the head centre
NOSE_TIP_DEPTH = -0.11

_DETECTOR_SIZE = 128
_LANDMARK_SIZE = 256
_ROI_SCALE = 1.5
_TRACK_EYES = (33, 263)  # outer eye corners: level them in the tracking ROI


@lru_cache(maxsize=1)
def blazeface_anchors() -> np.ndarray:
    """The 896 short-range SSD anchor centres ``[896, 2]`` in [0, 1] (fixed anchor size 1).

    SsdAnchorsCalculator with strides (8, 16, 16, 16) on a 128 input: layers of equal stride
    share a grid, 2 anchors per cell on the 16x16 grid and 6 on the 8x8 grid.
    """
    centres = []
    for grid, per_cell in ((16, 2), (8, 6)):
        ys, xs = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
        cell = np.stack([(xs + 0.5) / grid, (ys + 0.5) / grid], -1).reshape(-1, 1, 2)
        centres.append(np.repeat(cell, per_cell, axis=1).reshape(-1, 2))
    return np.concatenate(centres).astype(np.float32)


@dataclass
class Detection:
    """A face box in image pixels with BlazeFace's 6 keypoints (eyes, nose, mouth, ears)."""

    centre: np.ndarray  # [2]
    size: np.ndarray  # [2] width, height
    keypoints: np.ndarray  # [6, 2]
    score: float


def decode_detections(regressors: np.ndarray, logits: np.ndarray, min_score: float,
                      iou_threshold: float = 0.3) -> list:
    """BlazeFace raw outputs ``[896, 16]``, ``[896]`` -> detections in [0, 1] tensor coords,
    merged by MediaPipe's weighted NMS (each kept box is the score-weighted mean of its cluster).
    """
    scores = 0.5 * (1.0 + np.tanh(0.5 * np.clip(logits, -100.0, 100.0)))  # stable sigmoid
    keep = np.nonzero(scores >= min_score)[0]
    if keep.size == 0:
        return []
    anchors = blazeface_anchors()[keep]
    raw = regressors[keep] / _DETECTOR_SIZE
    centre = raw[:, 0:2] + anchors
    size = raw[:, 2:4]
    keypoints = raw[:, 4:16].reshape(-1, 6, 2) + anchors[:, None, :]
    boxes = np.concatenate([centre - size / 2, centre + size / 2], 1)
    s = scores[keep]
    order = list(np.argsort(-s))
    out = []
    while order:
        best = order[0]
        iou = _iou(boxes[best], boxes[order])
        cluster = [order[i] for i in np.nonzero(iou > iou_threshold)[0]]
        w = s[cluster][:, None]
        out.append(Detection((centre[cluster] * w).sum(0) / w.sum(),
                             (size[cluster] * w).sum(0) / w.sum(),
                             (keypoints[cluster] * w[:, :, None]).sum(0) / w.sum(),
                             float(s[best])))
        order = [o for o, v in zip(order, iou) if v <= iou_threshold]
    return out


def _iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    lo = np.maximum(box[:2], boxes[:, :2])
    hi = np.minimum(box[2:], boxes[:, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=1)
    area = lambda b: np.prod(np.clip(b[..., 2:] - b[..., :2], 0, None), axis=-1)
    return inter / np.maximum(area(box) + area(boxes) - inter, 1e-12)


@dataclass
class Roi:
    """A rotated square region in image pixels: ``centre``, side ``size``, ``angle`` (radians)."""

    centre: np.ndarray
    size: float
    angle: float

    @staticmethod
    def around(points: np.ndarray, left: np.ndarray, right: np.ndarray) -> "Roi":
        """1.5x the axis-aligned box of ``points``, rotated so ``left -> right`` is level."""
        lo, hi = points.min(0), points.max(0)
        angle = -math.atan2(-(right[1] - left[1]), right[0] - left[0])
        return Roi((lo + hi) / 2, float(max(hi - lo)) * _ROI_SCALE, angle)

    def linear(self, out_size: int) -> np.ndarray:
        """``L`` with ``src = L @ dst + b`` (continuous coords) for an ``out_size`` square crop."""
        c, s = math.cos(self.angle), math.sin(self.angle)
        return np.array([[c, -s], [s, c]]) * (self.size / out_size)

    def offset(self, out_size: int) -> np.ndarray:
        return self.centre - self.linear(out_size) @ np.full(2, out_size / 2)


def warp_crop(image: np.ndarray, linear: np.ndarray, offset: np.ndarray, size: int) -> np.ndarray:
    """Crop ``[size, size]`` with ``src = linear @ dst + offset`` in continuous pixel coords.

    OpenCV samples at integer indices (pixel centres at +0), hence the half-pixel shifts.
    """
    import cv2

    b = linear @ np.full(2, 0.5) + offset - 0.5
    matrix = np.concatenate([linear, b[:, None]], 1)
    return cv2.warpAffine(image, matrix, (size, size),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _member(bundle: zipfile.ZipFile, where: str, member: str) -> bytes:
    """One file of the bundle; a missing or damaged member is the user's file's problem."""
    try:
        return bundle.read(member)
    except KeyError:
        raise InputError(f"face landmarker bundle {where} has no {member} "
                         f"(holds: {', '.join(bundle.namelist())})") from None
    except (zipfile.BadZipFile, zlib.error, EOFError) as err:
        raise InputError(f"face landmarker bundle {where}: {member} is damaged ({err})") \
            from None


def _interpreter(bundle: zipfile.ZipFile, where: str, member: str, num_threads: int):
    from ai_edge_litert.interpreter import Interpreter

    try:
        it = Interpreter(model_content=_member(bundle, where, member), num_threads=num_threads)
        it.allocate_tensors()
    except (ValueError, RuntimeError) as err:
        raise InputError(f"face landmarker bundle {where}: {member} is not a loadable "
                         f".tflite ({err})") from None
    return it


class _Model:
    """One LiteRT interpreter with named outputs: ``model(x) -> [outputs...]``."""

    def __init__(self, interpreter):
        self.it = interpreter
        self.input = interpreter.get_input_details()[0]["index"]
        self.outputs = [d["index"] for d in interpreter.get_output_details()]

    def __call__(self, x: np.ndarray) -> list:
        self.it.set_tensor(self.input, np.ascontiguousarray(x, np.float32))
        self.it.invoke()
        return [self.it.get_tensor(i) for i in self.outputs]


class MediaPipeLandmarks(LandmarkSource):
    """478 face landmarks + 52 blendshape scores per frame from ``face_landmarker.task``.

    In video mode (``tracking=True``) the ROI comes from the previous frame's landmarks and the
    detector runs only when the face is lost, as MediaPipe's VIDEO running mode does.
    """

    def __init__(self, model_path: "str | Path | None" = None,
                 min_detection_confidence: float = 0.5, min_presence_confidence: float = 0.5,
                 tracking: bool = True, blendshapes: bool = True, num_threads: int = 1):
        """``model_path`` None: the packaged bundle (``framework/data/models``, verified)."""
        from framework.data.models import FACE_LANDMARKER, model_content

        for name, v in (("min_detection_confidence", min_detection_confidence),
                        ("min_presence_confidence", min_presence_confidence)):
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"landmarks.{name}={v}: must be in [0, 1]")
        path, content = model_content(model_path, FACE_LANDMARKER, "face landmarker model",
                                      "set data.landmark_model or ROUNDTABLE_FACE_LANDMARKER")
        try:
            bundle = zipfile.ZipFile(io.BytesIO(content))
        except zipfile.BadZipFile:
            raise InputError(f"face landmarker model {path} is not a .task bundle (a zip of "
                             f"{DETECTOR}, {LANDMARKS}, {BLENDSHAPES})") from None
        try:
            import ai_edge_litert  # noqa: F401
        except ImportError:
            raise ConfigError("real-face landmarks need LiteRT: pip install "
                              "'roundtable[mediapipe]' (ai-edge-litert)") from None
        with bundle:
            self._detector = _Model(_interpreter(bundle, path, DETECTOR, num_threads))
            self._landmarker = _Model(_interpreter(bundle, path, LANDMARKS, num_threads))
            self._blendshapes = _Model(_interpreter(bundle, path, BLENDSHAPES, num_threads)) \
                if blendshapes else None
            face = _canonical_face(bundle, path)
        self.model_path = path
        self.min_detection = min_detection_confidence
        self.min_presence = min_presence_confidence
        self.tracking = tracking
        self.layout = LandmarkLayout(LAYOUT, face.points, face.stable, face.weights)
        self._previous: Optional[np.ndarray] = None

    def reset(self) -> None:
        self._previous = None

    def detect_faces(self, image: np.ndarray) -> list:
        """BlazeFace on the whole ``[H, W, 3]`` RGB uint8 image -> detections in image pixels."""
        h, w = image.shape[:2]
        scale = _DETECTOR_SIZE / max(h, w)  # letterbox: fit, centre, pad black
        pad = (np.full(2, _DETECTOR_SIZE) - scale * np.array([w, h])) / 2
        linear = np.eye(2) / scale
        tensor = warp_crop(image, linear, -pad / scale, _DETECTOR_SIZE)
        reg, cls = self._detector(tensor[None].astype(np.float32) / 127.5 - 1.0)
        found = decode_detections(reg[0], cls[0, :, 0], self.min_detection)
        for d in found:  # tensor [0, 1] -> image pixels
            d.centre = (d.centre * _DETECTOR_SIZE - pad) / scale
            d.size = d.size * _DETECTOR_SIZE / scale
            d.keypoints = (d.keypoints * _DETECTOR_SIZE - pad) / scale
        return found

    def _landmarks_in(self, image: np.ndarray, roi: Roi) -> tuple:
        """Run the landmark model on ``roi``: (points [478, 3] image pixels, presence)."""
        linear, offset = roi.linear(_LANDMARK_SIZE), roi.offset(_LANDMARK_SIZE)
        crop = warp_crop(image, linear, offset, _LANDMARK_SIZE)
        raw, presence, _ = self._landmarker(crop[None].astype(np.float32) / 255.0)
        local = raw.reshape(NUM_LANDMARKS, 3).astype(np.float64)
        points = np.empty_like(local)
        points[:, :2] = local[:, :2] @ linear.T + offset
        points[:, 2] = local[:, 2] * roi.size / _LANDMARK_SIZE
        return points, float(1.0 / (1.0 + np.exp(-float(presence.ravel()[0]))))

    def blendshape_scores(self, points_2d: np.ndarray) -> np.ndarray:
        """52 ARKit scores from 478 landmarks in image pixels (the model normalises itself)."""
        subset = points_2d[BLENDSHAPE_SUBSET, :2][None].astype(np.float32)
        return np.asarray(self._blendshapes(subset)[0], np.float64).reshape(-1)

    def detect(self, image: np.ndarray) -> Optional[LandmarkResult]:
        image = self.check_image(image)
        roi = None
        if self.tracking and self._previous is not None:
            p = self._previous
            roi = Roi.around(p[:, :2], p[_TRACK_EYES[0], :2], p[_TRACK_EYES[1], :2])
        if roi is None:
            faces = self.detect_faces(image)
            if not faces:
                return None
            best = max(faces, key=lambda d: d.score)
            kp = best.keypoints
            roi = Roi.around(np.stack([best.centre - best.size / 2, best.centre + best.size / 2]),
                             kp[0], kp[1])
        points, presence = self._landmarks_in(image, roi)
        if presence < self.min_presence:
            if self._previous is None:
                return None
            self._previous = None  # lost the track: detect afresh on this frame
            return self.detect(image)
        self._previous = points if self.tracking else None
        scores = self.blendshape_scores(points) if self._blendshapes is not None else None
        return LandmarkResult(points_2d=points[:, :2].copy(), points_3d=points,
                              confidence=presence, blendshapes=scores)


@dataclass
class CanonicalFace:
    """MediaPipe's canonical face in Roundtable's head frame, and its rigid-fit landmark basis.

    ``points [478, 3]`` in metres (iris rows 468-477 are NaN: the canonical mesh has 468
    vertices); ``stable`` / ``weights``: the bundle's own "procrustes landmark basis", the
    points MediaPipe's geometry pipeline trusts for head pose (forehead, nose bridge, cheeks by
    the ears, eye corners).
    """

    points: np.ndarray
    stable: np.ndarray
    weights: np.ndarray
    #: the canonical mesh's triangles ``[T, 3]`` (indices into ``points``): a fitted face
    #: model's landmarks are a surface with them (the face-surface prior in training)
    triangles: np.ndarray


def canonical_face(model_path: "str | Path") -> CanonicalFace:
    """Read the canonical face from the bundle's geometry metadata (a small protobuf).

    The mesh is in cm with y up and z towards the viewer; Roundtable's head frame is metres,
    y down, z into the face, origin at eye height with the nose tip at ``NOSE_TIP_DEPTH``.
    """
    try:
        with zipfile.ZipFile(model_path) as bundle:
            return _canonical_face(bundle, str(model_path))
    except (OSError, zipfile.BadZipFile) as err:
        raise InputError(f"face landmarker model {model_path}: cannot read {GEOMETRY}: "
                         f"{err}") from None


def _canonical_face(bundle: zipfile.ZipFile, where: str) -> CanonicalFace:
    blob = _member(bundle, where, GEOMETRY)
    try:
        fields = list(_protobuf_fields(blob))
        mesh = next(v for f, _, v in fields if f == 1)
        floats = np.array([np.frombuffer(v, "<f4")[0] for f, wt, v in _protobuf_fields(mesh)
                           if f == 3 and wt == 5], np.float64)
        vertices = floats.reshape(-1, 5)[:, :3]  # x, y, z, u, v
        basis = [dict((f, v) for f, _, v in _protobuf_fields(v)) for f, _, v in fields if f == 2]
        stable = np.array([b[1] for b in basis], np.int64)
        weights = np.array([np.frombuffer(b[2], "<f4")[0] for b in basis], np.float64)
        triangles = np.array([v for f, wt, v in _protobuf_fields(mesh) if f == 4 and wt == 0],
                             np.int64).reshape(-1, 3)
    except (StopIteration, ValueError, KeyError, IndexError) as err:
        raise InputError(f"face landmarker model {where}: damaged {GEOMETRY} ({err})") from None
    if vertices.shape[0] != 468 or len(stable) < 3 or not len(triangles) or \
            triangles.max() >= 468:
        raise InputError(f"face landmarker model {where}: {GEOMETRY} holds {vertices.shape[0]} "
                         f"vertices, {len(stable)} basis points and {len(triangles)} triangles, "
                         "expected 468 vertices indexed by the triangles and >= 3 points")
    points = np.full((NUM_LANDMARKS, 3), np.nan)
    points[:468] = vertices * np.array([0.01, -0.01, -0.01])
    points[:468] -= [0.0, points[[33, 263], 1].mean(), points[4, 2] - NOSE_TIP_DEPTH]
    return CanonicalFace(points, stable, weights, triangles)


def packaged_face_triangles() -> np.ndarray:
    """The canonical mesh's triangles from the packaged FaceLandmarker bundle (verified)."""
    from framework.data.models import FACE_LANDMARKER, model_content

    path, content = model_content(None, FACE_LANDMARKER, "face landmarker model",
                                  "set data.landmark_model or ROUNDTABLE_FACE_LANDMARKER")
    with zipfile.ZipFile(io.BytesIO(content)) as bundle:
        return _canonical_face(bundle, path).triangles


def _protobuf_fields(blob: bytes):
    """(field number, wire type, value) of a protobuf message: enough for the geometry file."""
    def varint(i):
        value = shift = 0
        while True:
            byte = blob[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                return value, i

    i = 0
    while i < len(blob):
        key, i = varint(i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = varint(i)
        elif wire == 1:
            value, i = blob[i:i + 8], i + 8
        elif wire == 2:
            n, i = varint(i)
            value, i = blob[i:i + n], i + n
        elif wire == 5:
            value, i = blob[i:i + 4], i + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        yield number, wire, value
