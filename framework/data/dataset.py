"""The dataset on disk: what preprocessing writes and the train task reads (format version 2).

Layout and keys are specified in ``docs/capture.md``. The writer validates everything before a
byte is written and writes atomically (a temporary directory, flushed to disk, swapped into
place), so a reader never sees half a dataset, even after a kill; the reader refuses other
formats and versions, paths that leave the dataset folder and implausible cameras, and names the
file or field when something is missing or damaged, instead of failing later inside training.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from framework.core.errors import ConfigError, InputError
from framework.core.io import atomic_dir
from framework.core.jsonread import parse_json, read_bytes

FORMAT = "roundtable-dataset"
#: 2: per-frame ``quality`` and ``excluded`` (frames the field must not learn). A version-1
#: reader would train on excluded frames without knowing, hence the bump.
VERSION = 2
SPLITS = ("train", "val")
#: the floor of the stored expression std, so a constant channel does not divide by zero.
STD_FLOOR = 1e-6
#: a camera farther than this from the head (metres, per axis) or with a focal length or
#: principal point beyond this many pixels captures no head: the value is damaged.
MAX_CAMERA_OFFSET_M = 100.0
MAX_INTRINSICS_PX = 1e6
#: the largest dataset.json read (a frame's entry is about 2 kB: half a million frames)
MAX_INDEX_BYTES = 2 ** 30


@dataclass
class FrameRecord:
    """One dataset frame: the writer's input (arrays), see ``docs/capture.md`` for meanings."""

    id: int
    image: np.ndarray  # [H, W, 3] uint8 RGB
    mask: np.ndarray  # [H, W] bool or uint8 0/255
    camera_to_head: np.ndarray  # [4, 4]
    intrinsics: np.ndarray  # [3, 3]
    expression: np.ndarray  # [C]
    landmarks_2d: np.ndarray  # [L, 2] crop pixels
    confidence: float = 1.0
    split: str = "train"
    residual_before: Optional[float] = None  # metres; None when no correction ran
    residual_after: Optional[float] = None
    quality: Dict[str, float] = field(default_factory=dict)  # framework/data/quality.py
    excluded: Optional[str] = None  # why the frame is not to be learnt; None: it is


@dataclass
class NovelViewRecord:
    """A ground-truth view of frame ``frame`` from round-table seat ``seat`` (synthetic data)."""

    frame: int
    seat: int
    image: np.ndarray  # [H, W, 3] uint8 RGB
    mask: np.ndarray  # [H, W] bool or uint8 0/255
    camera_to_head: np.ndarray  # [4, 4]
    intrinsics: np.ndarray  # [3, 3]


def held_out_split(n_frames: int, val_fraction: float,
                   yaw: Optional[np.ndarray] = None) -> List[str]:
    """``train``/``val`` labels: the last ``val_fraction`` of the frames, consecutive, are held
    out (self-reenactment as INSTA and FlashAvatar evaluate it: the clip's own cameras and
    expressions, after everything training saw).

    ``n_val = floor(n_frames * val_fraction + 0.5)`` (half rounds up), then, when the fraction is
    positive and there are two frames or more, clamped to ``[1, n_frames - 1]``: at least one
    held-out frame and at least one train frame. A single frame is train only.
    """
    n_val = math.floor(n_frames * val_fraction + 0.5)
    if val_fraction > 0 and n_frames >= 2:
        n_val = min(max(n_val, 1), n_frames - 1)
    if yaw is None:
        return ["train"] * (n_frames - n_val) + ["val"] * n_val
    # held out by angle: the n_val frames most turned towards the side the clip turns most,
    # the nearest a monocular clip has to a seat's view (``data.held_out=yaw``)
    yaw = np.asarray(yaw, np.float64).reshape(-1)
    if yaw.shape != (n_frames,):
        raise InputError(f"held_out_split: {yaw.shape[0]} yaw values for {n_frames} frames")
    turn = yaw - np.median(yaw)
    side = 1.0 if turn.max() >= -turn.min() else -1.0
    labels = np.array(["train"] * n_frames, dtype=object)
    labels[np.argsort(-side * turn, kind="stable")[:n_val]] = "val"
    return labels.tolist()


# ----------------------------------------------------------------------------------- writing

def _matrix(value: Any, shape: Tuple[int, ...], where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise InputError(f"{where}: expected shape {list(shape)}, got {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise InputError(f"{where} contains NaN or inf")
    return arr


def check_camera(c2h: Any, K: Any, where: str) -> Tuple[np.ndarray, np.ndarray]:
    """A plausible ``camera_to_head`` (rigid, within ``MAX_CAMERA_OFFSET_M``) and pinhole
    intrinsics, as float64, or an InputError naming ``where``: for every camera from outside
    (a dataset's frames and novel views, a render camera path)."""
    from framework.geometry.rigid import is_rigid

    T = _matrix(c2h, (4, 4), f"{where}.camera_to_head")
    if np.abs(T[:3, 3]).max() > MAX_CAMERA_OFFSET_M:
        raise InputError(f"{where}.camera_to_head: translation {T[:3, 3].tolist()} m is outside "
                         f"the plausible range (within {MAX_CAMERA_OFFSET_M:g} m of the head)")
    if not is_rigid(T, tol=1e-4):
        raise InputError(f"{where}.camera_to_head is not a rigid transform (orthonormal "
                         "rotation with det +1, last row 0 0 0 1)")
    Km = _matrix(K, (3, 3), f"{where}.intrinsics")
    if np.abs(Km).max() > MAX_INTRINSICS_PX:
        raise InputError(f"{where}.intrinsics: {np.abs(Km).max():g} px is outside the plausible "
                         f"range (focal lengths, principal point within {MAX_INTRINSICS_PX:g} px)")
    if not (Km[0, 0] > 0 and Km[1, 1] > 0 and np.allclose(Km[2], [0, 0, 1])
            and Km[1, 0] == 0 and Km[2, 0] == 0):
        raise InputError(f"{where}.intrinsics is not a pinhole matrix [[fx,0,cx],[0,fy,cy],"
                         f"[0,0,1]] with fx, fy > 0: {Km.tolist()}")
    return T, Km


def _check_box(value: Any, where: str) -> np.ndarray:
    box = _matrix(value, (6,), where)
    if not (box[3:] > box[:3]).all():
        raise InputError(f"{where} {box.tolist()}: max must exceed min on every axis")
    if np.abs(box).max() > MAX_CAMERA_OFFSET_M:
        raise InputError(f"{where} {box.tolist()} is outside the plausible range (within "
                         f"{MAX_CAMERA_OFFSET_M:g} m of the head)")
    return box


def _mask_u8(mask: np.ndarray, size: Tuple[int, int], where: str) -> np.ndarray:
    mask = np.asarray(mask)
    if mask.shape != size:
        raise InputError(f"{where}.mask: expected shape {list(size)}, got {list(mask.shape)}")
    if mask.dtype == bool:
        return mask.astype(np.uint8) * 255
    if mask.dtype != np.uint8 or not np.isin(mask, (0, 255)).all():
        raise InputError(f"{where}.mask: expected bool or uint8 with values 0/255")
    return mask


def _image_u8(image: np.ndarray, size: Tuple[int, int], where: str) -> np.ndarray:
    image = np.asarray(image)
    if image.shape != size + (3,) or image.dtype != np.uint8:
        raise InputError(f"{where}.image: expected uint8 [{size[0]}, {size[1]}, 3], got "
                         f"{image.dtype} {list(image.shape)}")
    return image


def _write_png(path: Path, array: np.ndarray) -> None:
    import cv2

    data = array[..., ::-1] if array.ndim == 3 else array  # RGB -> OpenCV's BGR
    if not cv2.imwrite(str(path), np.ascontiguousarray(data)):
        raise InputError(f"could not write {path}")


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(f"a dataset value is {value}; dataset.json holds finite numbers only")
    return value


def _quality(value: Any, where: str) -> Dict[str, float]:
    if not isinstance(value, Mapping):
        raise InputError(f"{where}.quality: expected a mapping of names to numbers")
    out = {}
    for k, v in value.items():
        if not isinstance(k, str) or isinstance(v, bool) or not isinstance(v, numbers.Real) \
                or not math.isfinite(v):
            raise InputError(f"{where}.quality[{k!r}]={v!r}: expected a finite number")
        out[k] = float(v)
    return out


def _normalisation(expressions: np.ndarray) -> Dict[str, List[float]]:
    return {"mean": expressions.mean(0).tolist(),
            "std": np.maximum(expressions.std(0), STD_FLOOR).tolist()}


def write_dataset(path: "str | os.PathLike[str]", frames: Sequence[FrameRecord], *,
                  scene_aabb: Sequence[float], provenance: Mapping[str, Any],
                  skipped_frames: Sequence[int] = (),
                  novel_views: Sequence[NovelViewRecord] = (),
                  face_model: "str | os.PathLike[str] | None" = None,
                  ground_truth: Optional[Mapping[str, Any]] = None) -> Path:
    """Validate and write a dataset directory atomically; returns its path.

    ``face_model`` is an existing ``.npz`` (written by ``framework.data.face_model``), copied in as
    ``face_model.npz``. ``provenance`` gives ``source`` and ``config``; the time and version are
    added. The expression normalisation is computed over the train frames. An existing dataset at
    ``path`` is replaced; any other non-empty directory there is refused.
    """
    import framework

    target = Path(path)
    if not frames:
        raise InputError("write_dataset: no frames to write")
    first = frames[0]
    size = tuple(np.asarray(first.image).shape[:2])
    n_expr = np.asarray(first.expression).reshape(-1).shape[0]
    n_lmk = np.asarray(first.landmarks_2d).reshape(-1, 2).shape[0]
    box = _check_box(scene_aabb, "scene_aabb")
    ids = [int(f.id) for f in frames]
    if len(set(ids)) != len(ids):
        raise InputError("write_dataset: frame ids are not unique")
    if set(ids) & set(int(i) for i in skipped_frames):
        raise InputError("write_dataset: a frame id is listed both as a frame and as skipped")
    if target.exists() and (not target.is_dir() or
                            (any(target.iterdir()) and not (target / "dataset.json").exists())):
        raise InputError(f"{target} exists and is not a Roundtable dataset; refusing to "
                         "overwrite it (choose another data.dataset_dir)")
    if face_model is not None and not Path(face_model).is_file():
        raise InputError(f"face model file {face_model} does not exist")

    entries, expressions = [], []
    for f in frames:
        where = f"frame {f.id}"
        T, K = check_camera(f.camera_to_head, f.intrinsics, where)
        e = _matrix(np.asarray(f.expression).reshape(-1), (n_expr,), f"{where}.expression")
        lm = _matrix(f.landmarks_2d, (n_lmk, 2), f"{where}.landmarks_2d")
        if f.split not in SPLITS:
            raise InputError(f"{where}.split={f.split!r}: must be one of {SPLITS}")
        if not (math.isfinite(f.confidence) and 0.0 <= f.confidence <= 1.0):
            raise InputError(f"{where}.confidence={f.confidence}: must be in [0, 1]")
        _image_u8(f.image, size, where)
        _mask_u8(f.mask, size, where)
        quality = _quality(f.quality, where)
        if f.excluded is not None and (not isinstance(f.excluded, str) or not f.excluded):
            raise InputError(f"{where}.excluded={f.excluded!r}: a non-empty reason or None")
        expressions.append(e)
        entries.append({"id": int(f.id), "image": f"images/{f.id:05d}.png",
                        "mask": f"masks/{f.id:05d}.png", "camera_to_head": T.tolist(),
                        "intrinsics": K.tolist(), "expression": e.tolist(),
                        "landmarks_2d": lm.tolist(), "confidence": float(f.confidence),
                        "split": f.split,
                        "residual_before": _jsonable(f.residual_before),
                        "residual_after": _jsonable(f.residual_after),
                        "quality": quality, "excluded": f.excluded})
    train = np.array([e for e, f in zip(expressions, frames)
                      if f.split == "train" and f.excluded is None])
    if len(train) == 0:
        excluded = sum(f.split == "train" and f.excluded is not None for f in frames)
        raise InputError("write_dataset: no frame is in the train split" if not excluded else
                         f"write_dataset: all {excluded} train frames are excluded (e.g. "
                         f"{next(f.excluded for f in frames if f.excluded)}); nothing is "
                         "left to train on")
    views = []
    for v in novel_views:
        where = f"novel view (frame {v.frame}, seat {v.seat})"
        if int(v.frame) not in ids:
            raise InputError(f"{where}: frame {v.frame} is not a frame of the dataset")
        T, K = check_camera(v.camera_to_head, v.intrinsics, where)
        _image_u8(v.image, size, where)
        _mask_u8(v.mask, size, where)
        stem = f"f{int(v.frame):05d}_s{int(v.seat)}"
        views.append({"frame": int(v.frame), "seat": int(v.seat), "image": f"novel/{stem}.png",
                      "mask": f"novel_masks/{stem}.png", "camera_to_head": T.tolist(),
                      "intrinsics": K.tolist()})
    if len({(v["frame"], v["seat"]) for v in views}) != len(views):
        raise InputError("write_dataset: two novel views share a (frame, seat)")

    meta = {"format": FORMAT, "version": VERSION, "image_size": list(size), "frames": entries,
            "skipped_frames": sorted(int(i) for i in skipped_frames), "expression_dim": n_expr,
            "expression_normalisation": _normalisation(train),
            "face_model": "face_model.npz" if face_model is not None else None,
            "scene_aabb": box.tolist(), "novel_views": views,
            "ground_truth": _jsonable(ground_truth) if ground_truth is not None else None,
            "provenance": {**_jsonable(dict(provenance)),
                           "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                           "roundtable_version": framework.__version__}}
    text = json.dumps(meta, indent=1) + "\n"

    with atomic_dir(target) as tmp:
        for sub in ("images", "masks") + (("novel", "novel_masks") if views else ()):
            (tmp / sub).mkdir()
        for f, entry in zip(frames, entries):
            _write_png(tmp / entry["image"], np.asarray(f.image))
            _write_png(tmp / entry["mask"], _mask_u8(f.mask, size, ""))
        for v, entry in zip(novel_views, views):
            _write_png(tmp / entry["image"], np.asarray(v.image))
            _write_png(tmp / entry["mask"], _mask_u8(v.mask, size, ""))
        if face_model is not None:
            shutil.copyfile(face_model, tmp / "face_model.npz")
        (tmp / "dataset.json").write_text(text)
    return target


# ----------------------------------------------------------------------------------- reading

def _read_png(path: Path, size: Tuple[int, int], color: bool) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise InputError(f"dataset file {path} is missing")
    data = cv2.imread(str(path), cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
    if data is None:
        raise InputError(f"dataset file {path} cannot be decoded (damaged PNG?)")
    if data.shape[:2] != size:
        raise InputError(f"dataset file {path} is {data.shape[1]}x{data.shape[0]}; the dataset "
                         f"says {size[1]}x{size[0]}")
    return data[..., ::-1] if color else data


def _file_inside(root: Path, name: Any, where: str) -> Path:
    """``root / name``, refused unless it is a file inside ``root``: dataset.json is untrusted,
    and an absolute path, a ``..`` or a symlink would have training read any file."""
    if not isinstance(name, str) or not name:
        raise InputError(f"{where}: path {name!r} is not a path relative to the dataset folder")
    path = root / name
    if Path(name).is_absolute() or ".." in Path(name).parts:
        raise InputError(f"{where}: path {name!r} leaves the dataset folder {root}; paths in "
                         "dataset.json are relative to it")
    if not path.resolve().is_relative_to(root.resolve()):
        raise InputError(f"{where}: path {name!r} leads outside the dataset folder {root} "
                         f"(through a symlink, to {path.resolve()})")
    if not path.is_file():
        raise InputError(f"{where} file {path} is missing")
    return path


class Dataset:
    """A validated dataset directory. Array accessors take ``split`` = ``train``, ``val`` or
    None and return float32 numpy arrays; ``tensors`` gives torch.

    A split is the frames a stage uses: ``train`` and ``val`` leave out the excluded frames
    (``excluded()``: occluded or badly fitted, see ``framework/data/quality.py``), so training
    never draws a ray from them and held-out scores skip them. None is every stored frame, in
    order.
    """

    def __init__(self, root: Path, meta: Dict[str, Any], digest: str = ""):
        self.root = root
        self.meta = meta
        #: SHA-256 of the dataset.json this was read from: what a checkpoint pins it by
        self.digest = digest
        H, W = meta["image_size"]
        self.image_size: Tuple[int, int] = (int(H), int(W))
        self.expression_dim: int = int(meta["expression_dim"])
        self.scene_aabb = np.asarray(meta["scene_aabb"], dtype=np.float32)
        self.skipped_frames: List[int] = [int(i) for i in meta["skipped_frames"]]
        norm = meta["expression_normalisation"]
        self.expression_mean = np.asarray(norm["mean"], dtype=np.float32)
        self.expression_std = np.asarray(norm["std"], dtype=np.float32)
        self.provenance: Dict[str, Any] = meta["provenance"]
        data = (self.provenance.get("config") or {}).get("data") or {}
        #: where the expression codes came from (``data.codes``: ``fit`` or ``blendshapes``)
        self.code_source: str = data.get("codes", "fit") if isinstance(data, dict) else "fit"
        self.ground_truth: Optional[Dict[str, Any]] = meta.get("ground_truth")
        self.face_model_path: Optional[Path] = (root / meta["face_model"]
                                                if meta.get("face_model") else None)

    # -- loading and validation
    @classmethod
    def load(cls, path: "str | os.PathLike[str]", digest: Optional[str] = None,
             named_by: str = "") -> "Dataset":
        """The dataset at ``path``; with ``digest``, only if its dataset.json has that SHA-256
        (the one a checkpoint was trained on, ``named_by`` says which), checked on the bytes
        that are then parsed."""
        root = Path(path)
        index = root / "dataset.json"
        if not index.is_file():
            raise InputError(f"{root} is not a dataset: {index} is missing")
        data = read_bytes(index, "dataset index", MAX_INDEX_BYTES)
        found = hashlib.sha256(data).hexdigest()
        if digest is not None and found != digest:
            raise InputError(f"{named_by} names the dataset {root}, but that is not the dataset "
                             "it was trained on (its dataset.json differs); give the dataset "
                             "to use explicitly")
        meta = parse_json(data, f"{index} (damaged?)", MAX_INDEX_BYTES)
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise InputError(f"{index} is not a {FORMAT} file (format="
                             f"{meta.get('format') if isinstance(meta, dict) else None!r})")
        version = meta.get("version")
        if version != VERSION:
            older = isinstance(version, int) and version < VERSION
            raise InputError(f"{index} has format version {version!r}; this Roundtable reads "
                             f"version {VERSION} " + (
                                 "(which adds per-frame quality flags and the last-10% held-out "
                                 "split): run task=preprocess on its source again" if older
                                 else "(a newer Roundtable wrote it?)"))
        cls._validate(root, index, meta)
        return cls(root, meta, found)

    @classmethod
    def named_by(cls, checkpoint: Path, reference: Dict[str, Any]) -> "Dataset":
        """The dataset a checkpoint was trained on: named relative to the checkpoint's folder
        and pinned by its digest (:meth:`reference`). A checkpoint is untrusted: an absolute
        path, or a folder holding another dataset, is refused before anything there is read."""
        name, digest = reference.get("dataset"), reference.get("dataset_digest")
        if not isinstance(name, str) or not name or not isinstance(digest, str):
            raise InputError(f"checkpoint {checkpoint} names no dataset; give the dataset to "
                             "use explicitly")
        if Path(name).is_absolute():
            raise InputError(f"checkpoint {checkpoint} names its dataset by the absolute path "
                             f"{name}; a checkpoint names it relative to itself (written by an "
                             "older Roundtable, or edited): give the dataset explicitly")
        root = checkpoint.parent / name
        if not (root / "dataset.json").is_file():
            raise InputError(f"checkpoint {checkpoint} names the dataset {root}, which is gone "
                             "(no dataset.json there); give the dataset to use explicitly")
        return cls.load(root, digest, f"checkpoint {checkpoint}")

    def reference(self, checkpoint: Path) -> Dict[str, str]:
        """How a checkpoint at ``checkpoint`` names this dataset (see :meth:`named_by`)."""
        return {"dataset": os.path.relpath(self.root.resolve(), checkpoint.parent.resolve()),
                "dataset_digest": self.digest}

    @staticmethod
    def _validate(root: Path, index: Path, meta: Dict[str, Any]) -> None:
        required = ("image_size", "frames", "skipped_frames", "expression_dim",
                    "expression_normalisation", "face_model", "scene_aabb", "novel_views",
                    "provenance")
        missing = [k for k in required if k not in meta]
        if missing:
            raise InputError(f"{index} lacks {', '.join(missing)}")
        try:
            size = np.asarray(meta["image_size"], dtype=np.int64)
            C = int(meta["expression_dim"])
            if size.shape != (2,) or (size <= 0).any():
                raise InputError(f"{index}: image_size {meta['image_size']} is not [H, W]")
            _check_box(meta["scene_aabb"], f"{index}: scene_aabb")
            norm = meta["expression_normalisation"]
            _matrix(norm["mean"], (C,), f"{index}: expression_normalisation.mean")
            std = _matrix(norm["std"], (C,), f"{index}: expression_normalisation.std")
            if (std < STD_FLOOR).any():  # 1e-300 is 0 in float32: codes / std is inf
                raise InputError(f"{index}: expression_normalisation.std must be at least "
                                 f"{STD_FLOOR:g} (the floor task=preprocess writes), has "
                                 f"{float(std.min()):g}")
            frames = meta["frames"]
            if not isinstance(frames, list) or not frames:
                raise InputError(f"{index}: no frames")
            n_lmk = np.asarray(frames[0]["landmarks_2d"]).reshape(-1, 2).shape[0]
            [int(i) for i in meta["skipped_frames"]]
            for i, fr in enumerate(frames):
                if not isinstance(fr, dict):
                    raise InputError(f"{index}: frames[{i}] is {fr!r}, not a frame record")
                where = f"{index}: frames[{i}] (id {fr.get('id')})"
                check_camera(fr["camera_to_head"], fr["intrinsics"], where)
                _matrix(fr["expression"], (C,), f"{where}.expression")
                _matrix(fr["landmarks_2d"], (n_lmk, 2), f"{where}.landmarks_2d")
                confidence = float(fr["confidence"])
                if not 0.0 <= confidence <= 1.0:  # NaN included
                    raise InputError(f"{where}.confidence={fr['confidence']!r}: must be in "
                                     "[0, 1]")
                int(fr["id"])
                for key in ("residual_before", "residual_after"):
                    None if fr[key] is None else float(fr[key])
                if fr["split"] not in SPLITS:
                    raise InputError(f"{where}.split={fr['split']!r}: must be one of {SPLITS}")
                _quality(fr["quality"], where)
                if fr["excluded"] is not None and not isinstance(fr["excluded"], str):
                    raise InputError(f"{where}.excluded must be a reason (text) or null")
                for key in ("image", "mask"):
                    _file_inside(root, fr[key], f"{where}: {key}")
            uses = Counter(int(fr["id"]) for fr in frames)
            repeated = sorted(i for i, n in uses.items() if n > 1)
            if repeated:
                raise InputError(f"{index}: frame id {repeated[0]} is used by "
                                 f"{uses[repeated[0]]} frames; ids must be unique")
            ids = set(uses)
            for i, v in enumerate(meta["novel_views"]):
                where = f"{index}: novel_views[{i}]"
                check_camera(v["camera_to_head"], v["intrinsics"], where)
                if int(v["frame"]) not in ids:
                    raise InputError(f"{where}: frame {v['frame']} is not a frame of the dataset")
                int(v["seat"])
                for key in ("image", "mask"):
                    _file_inside(root, v[key], f"{where}: {key}")
            if meta["face_model"]:
                _file_inside(root, meta["face_model"], f"{index}: face model")
        except (KeyError, TypeError, ValueError, AttributeError, IndexError,
                OverflowError) as err:
            raise InputError(f"{index} is damaged: bad or missing field {err}") from None

    # -- selection
    def _stored(self, split: Optional[str]) -> List[Dict[str, Any]]:
        """Every stored frame of ``split`` (None: all), excluded ones included."""
        if split is None:
            return self.meta["frames"]
        if split not in SPLITS:
            raise ConfigError(f"unknown split {split!r}; choices: {', '.join(SPLITS)} or None")
        return [f for f in self.meta["frames"] if f["split"] == split]

    def _frames(self, split: Optional[str]) -> List[Dict[str, Any]]:
        frames = self._stored(split)
        return frames if split is None else [f for f in frames if f["excluded"] is None]

    def excluded(self, split: Optional[str] = None) -> Dict[int, str]:
        """``{frame id: reason}`` of the excluded frames (of ``split``; None: all)."""
        return {int(f["id"]): f["excluded"] for f in self._stored(split)
                if f["excluded"] is not None}

    def __len__(self) -> int:
        return len(self.meta["frames"])

    def _stack(self, split: Optional[str], key: str, shape: Tuple[int, ...]) -> np.ndarray:
        rows = [f[key] for f in self._frames(split)]
        return np.asarray(rows, dtype=np.float32).reshape((len(rows),) + shape)

    # -- per-frame arrays
    def ids(self, split: Optional[str] = None) -> np.ndarray:
        return np.array([f["id"] for f in self._frames(split)], dtype=np.int64)

    def images(self, split: Optional[str] = None) -> np.ndarray:
        """``[F, H, W, 3]`` float32 RGB in [0, 1]."""
        imgs = [_read_png(self.root / f["image"], self.image_size, True)
                for f in self._frames(split)]
        return np.asarray(imgs, dtype=np.float32).reshape((-1,) + self.image_size + (3,)) / 255.0

    def masks(self, split: Optional[str] = None) -> np.ndarray:
        """``[F, H, W]`` float32 in {0, 1}."""
        ms = [_read_png(self.root / f["mask"], self.image_size, False)
              for f in self._frames(split)]
        return (np.asarray(ms).reshape((-1,) + self.image_size) >= 128).astype(np.float32)

    def cameras(self, split: Optional[str] = None) -> np.ndarray:
        """``[F, 4, 4]`` camera-to-head matrices."""
        return self._stack(split, "camera_to_head", (4, 4))

    def intrinsics(self, split: Optional[str] = None) -> np.ndarray:
        return self._stack(split, "intrinsics", (3, 3))

    def expressions(self, split: Optional[str] = None) -> np.ndarray:
        """``[F, C]`` raw expression codes (normalise with ``expression_mean/std``)."""
        return self._stack(split, "expression", (self.expression_dim,))

    def landmarks(self, split: Optional[str] = None) -> np.ndarray:
        """``[F, L, 2]`` 2-D landmarks in crop pixels."""
        frames = self._frames(split)
        n = len(np.asarray(frames[0]["landmarks_2d"]).reshape(-1, 2)) if frames else 0
        return self._stack(split, "landmarks_2d", (n, 2))

    def confidences(self, split: Optional[str] = None) -> np.ndarray:
        return np.array([f["confidence"] for f in self._frames(split)], dtype=np.float32)

    def residuals(self, split: Optional[str] = None) -> Tuple[np.ndarray, np.ndarray]:
        """Correction residuals ``(before [F], after [F])`` in metres; NaN where not recorded."""
        def col(key: str) -> np.ndarray:
            return np.array([np.nan if f[key] is None else f[key] for f in self._frames(split)],
                            dtype=np.float32)
        return col("residual_before"), col("residual_after")

    def tensors(self, split: Optional[str] = None, device: Any = None) -> Dict[str, Any]:
        """Images, masks, cameras, intrinsics and expressions of a split as float32 torch tensors."""
        import torch

        arrays = {"images": self.images(split), "masks": self.masks(split),
                  "cameras": self.cameras(split), "intrinsics": self.intrinsics(split),
                  "expressions": self.expressions(split)}
        return {k: torch.from_numpy(v).to(device) for k, v in arrays.items()}

    def novel_views(self) -> List[NovelViewRecord]:
        """The ground-truth views from other seats, as written (uint8 images, 0/255 masks)."""
        views = []
        for v in self.meta["novel_views"]:
            views.append(NovelViewRecord(
                frame=int(v["frame"]), seat=int(v["seat"]),
                image=np.ascontiguousarray(_read_png(self.root / v["image"], self.image_size,
                                                     True)),
                mask=_read_png(self.root / v["mask"], self.image_size, False),
                camera_to_head=np.asarray(v["camera_to_head"], dtype=np.float64),
                intrinsics=np.asarray(v["intrinsics"], dtype=np.float64)))
        return views
