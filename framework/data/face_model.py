"""The linear face model both pose estimators share, its ``.npz`` file, and how a clip builds one.

``shape(identity, expression) = mean + identity_basis . identity + expression_basis . expression``
gives ``[L, 3]`` landmark positions in the head frame (metres, docs/capture.md). The expression
basis *is* the expression space of the whole system: training codes (threedmm) and live codes
(landmark) are coefficients of the same basis, so they mean the same thing.

``.npz`` layout (format ``roundtable-face-model``, version 1), so users can convert BFM, FLAME or
Surrey models by sampling them at their landmark layout:

========================  ==========  =========================================================
key                       shape       meaning
========================  ==========  =========================================================
``format``, ``version``   scalar      ``"roundtable-face-model"``, ``1``
``mean``                  [L, 3]      mean landmark positions, head frame, metres
``identity_basis``        [K, L, 3]   identity directions (K may be 0)
``expression_basis``      [C, L, 3]   expression directions (C >= 1)
``stable``                [S]         indices of landmarks that do not move with expression
                                      (forehead, nose bridge, temples, ears), S >= 3
``stable_weights``        [S]         optional, > 0: weight of each stable point in rigid fits
``identity``              [K]         optional: this subject's identity coefficients (zeros)
``layout``                scalar      name of the landmark layout (``mediapipe-478``, ...)
========================  ==========  =========================================================

Coefficients are unit-scaled: a model built from a clip scales each basis vector by the standard
deviation of its component, so codes are O(1) and a unit Gaussian prior fits them.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import numpy as np

from framework.core.errors import ConfigError, InputError
from framework.core.io import atomic_path

FORMAT = "roundtable-face-model"
VERSION = 1


@dataclass
class FaceModel:
    mean: np.ndarray  # [L, 3]
    expression_basis: np.ndarray  # [C, L, 3]
    stable: np.ndarray  # [S] int
    identity_basis: np.ndarray = field(default_factory=lambda: np.zeros((0, 0, 3)))
    identity: Optional[np.ndarray] = None  # [K]
    stable_weights: Optional[np.ndarray] = None  # [S]
    layout: str = "unknown"

    def __post_init__(self) -> None:
        self.mean = np.asarray(self.mean, np.float64)
        L = self.mean.shape[0] if self.mean.ndim == 2 else -1
        if self.identity_basis.size == 0:
            self.identity_basis = np.zeros((0, max(L, 0), 3))
        self.identity_basis = np.asarray(self.identity_basis, np.float64)
        self.expression_basis = np.asarray(self.expression_basis, np.float64)
        self.stable = np.asarray(self.stable).astype(np.int64).reshape(-1)
        if self.identity is None:
            self.identity = np.zeros(self.identity_basis.shape[0])
        self.identity = np.asarray(self.identity, np.float64).reshape(-1)
        if self.stable_weights is None:
            self.stable_weights = np.ones(len(self.stable))
        self.stable_weights = np.asarray(self.stable_weights, np.float64).reshape(-1)
        self.validate()

    @property
    def num_landmarks(self) -> int:
        return self.mean.shape[0]

    @property
    def expression_dim(self) -> int:
        return self.expression_basis.shape[0]

    @property
    def identity_dim(self) -> int:
        return self.identity_basis.shape[0]

    def validate(self, where: str = "face model") -> None:
        """Shapes, finiteness, index ranges and a stable set that determines a rotation."""
        def need(ok: bool, what: str) -> None:
            if not ok:
                raise InputError(f"{where}: {what}")

        need(self.mean.ndim == 2 and self.mean.shape[1] == 3 and self.mean.shape[0] >= 3,
             f"'mean' must be [L>=3, 3], got {list(self.mean.shape)}")
        L = self.mean.shape[0]
        need(self.expression_basis.ndim == 3 and self.expression_basis.shape[1:] == (L, 3)
             and self.expression_basis.shape[0] >= 1,
             f"'expression_basis' must be [C>=1, {L}, 3], got {list(self.expression_basis.shape)}")
        need(self.identity_basis.ndim == 3 and self.identity_basis.shape[1:] == (L, 3),
             f"'identity_basis' must be [K, {L}, 3], got {list(self.identity_basis.shape)}")
        need(self.identity.shape == (self.identity_basis.shape[0],),
             f"'identity' must be [{self.identity_basis.shape[0]}], got {list(self.identity.shape)}")
        for name in ("mean", "expression_basis", "identity_basis", "identity", "stable_weights"):
            need(bool(np.isfinite(getattr(self, name)).all()), f"'{name}' contains NaN or inf")
        need(len(self.stable) >= 3, f"'stable' needs >= 3 landmark indices, got {len(self.stable)}")
        need(bool(((self.stable >= 0) & (self.stable < L)).all()),
             f"'stable' indices must lie in [0, {L})")
        need(len(np.unique(self.stable)) == len(self.stable), "'stable' has repeated indices")
        need(self.stable_weights.shape == self.stable.shape and bool((self.stable_weights > 0).all()),
             f"'stable_weights' must be [{len(self.stable)}] and > 0")
        pts = self.mean[self.stable] - self.mean[self.stable].mean(0)
        s = np.linalg.svd(pts, compute_uv=False)
        need(s[1] > 1e-6 * max(s[0], 1e-12), "the stable landmarks are collinear: they cannot "
             "fix a head rotation")

    def identity_shape(self) -> np.ndarray:
        """``[L, 3]``: this subject's neutral face (mean + identity)."""
        return self.mean + np.tensordot(self.identity, self.identity_basis, 1)

    def shape(self, expression: Optional[np.ndarray] = None,
              identity: Optional[np.ndarray] = None) -> np.ndarray:
        """``[..., L, 3]`` for expression codes ``[..., C]`` (None: neutral)."""
        ident = self.identity if identity is None else np.asarray(identity, np.float64)
        base = self.mean + np.tensordot(ident, self.identity_basis, 1)
        if expression is None:
            return base
        e = np.asarray(expression, np.float64)
        if e.shape[-1] != self.expression_dim:
            raise InputError(f"expression code has {e.shape[-1]} channels; the face model has "
                             f"{self.expression_dim}")
        return base + np.tensordot(e, self.expression_basis, 1)

    # -- file ---------------------------------------------------------------------------------

    def arrays(self) -> Dict[str, np.ndarray]:
        """The numeric arrays of the ``.npz`` layout (what :meth:`from_arrays` reads back)."""
        return {"mean": self.mean, "identity_basis": self.identity_basis,
                "expression_basis": self.expression_basis, "stable": self.stable,
                "stable_weights": self.stable_weights, "identity": self.identity}

    def save(self, path: "str | Path") -> None:
        """Write the ``.npz`` atomically (layout above)."""
        buf = io.BytesIO()
        np.savez(buf, format=np.array(FORMAT), version=np.array(VERSION),
                 layout=np.array(self.layout), **self.arrays())
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.getvalue())

    @classmethod
    def load(cls, path: "str | Path") -> "FaceModel":
        """Read and validate a ``.npz`` face model; every problem names the file and the key."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"face model {path} does not exist")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except Exception as err:
            raise InputError(f"face model {path} is not a readable .npz file: {err}") from None
        fmt = str(arrays.get("format", ""))
        if fmt != FORMAT:
            raise InputError(f"face model {path}: format is {fmt!r}, expected {FORMAT!r} "
                             "(see framework/data/face_model.py for the layout)")
        version = int(arrays.get("version", -1))
        if version != VERSION:
            raise InputError(f"face model {path}: version {version}, this Roundtable reads "
                             f"version {VERSION}")
        return cls.from_arrays(arrays, where=f"face model {path}")

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], where: str = "face model") -> "FaceModel":
        """A model from the ``.npz`` layout's arrays (numpy arrays or CPU tensors), e.g. the
        copy a checkpoint carries; problems name ``where`` and the key."""
        arrays = {k: np.asarray(v.numpy() if hasattr(v, "numpy") else v)
                  for k, v in arrays.items()}
        for key in ("mean", "expression_basis", "stable"):
            if key not in arrays:
                raise InputError(f"{where}: missing key '{key}'")
        if arrays["stable"].dtype.kind not in "iu":
            raise InputError(f"{where}: 'stable' must hold integer indices")
        try:
            return cls(mean=arrays["mean"], expression_basis=arrays["expression_basis"],
                       stable=arrays["stable"],
                       identity_basis=arrays.get("identity_basis", np.zeros((0, 0, 3))),
                       identity=arrays.get("identity"),
                       stable_weights=arrays.get("stable_weights"),
                       layout=str(arrays.get("layout", "unknown")))
        except InputError as err:
            raise InputError(f"{where}: {str(err).removeprefix('face model: ')}") from None
        except (ValueError, TypeError) as err:
            raise InputError(f"{where}: malformed array: {err}") from None

    # -- building from a clip -----------------------------------------------------------------

    @classmethod
    def from_clip(cls, points_3d: np.ndarray, stable: np.ndarray, reference: np.ndarray,
                  max_components: int = 16, explained_variance: float = 0.98,
                  stable_weights: Optional[np.ndarray] = None, layout: str = "unknown",
                  iterations: int = 3) -> "FaceModel":
        """The subject's own model from per-frame 3-D landmarks ``[F, L, 3]`` (any units/frame).

        Each frame's landmarks are similarity-aligned (Umeyama) on the stable points, first to
        ``reference`` (``[L, 3]``, head frame, metres; rows of NaN where unknown) and then, for a
        few rounds, to the clip's own mean (generalised Procrustes); the mean is finally placed
        onto the reference, which fixes metric scale, axes and origin. The mean is the identity;
        the expression basis is the principal components of the residuals, as many as explain
        ``explained_variance`` of their variance (at most ``max_components``).
        """
        from framework.geometry.rigid import kabsch, transform_points

        P = np.asarray(points_3d, np.float64)
        ref = np.asarray(reference, np.float64)
        stable = np.asarray(stable, np.int64)
        if P.ndim != 3 or P.shape[2] != 3:
            raise InputError(f"face model from clip: points [F, L, 3] expected, got {list(P.shape)}")
        if ref.shape != P.shape[1:]:
            raise InputError(f"face model from clip: reference {list(ref.shape)} does not match "
                             f"the landmarks {list(P.shape[1:])}")
        if not np.isfinite(P).all():
            raise InputError("face model from clip: landmarks contain NaN or inf")
        if not np.isfinite(ref[stable]).all():
            raise InputError("face model from clip: the reference lacks some stable landmarks")
        if not 0 < explained_variance <= 1:
            raise ConfigError(f"explained_variance={explained_variance}: must be in (0, 1]")
        if max_components < 1:
            raise ConfigError(f"max_components={max_components}: must be >= 1")
        F = P.shape[0]
        if F < 2:
            raise InputError(f"face model from clip: {F} frame(s) with a face; building an "
                             "expression basis needs at least 2")
        w = None if stable_weights is None else np.repeat(np.reshape(stable_weights, (1, -1)), F, 0)
        target = np.repeat(ref[stable][None], F, 0)
        for _ in range(iterations + 1):
            T, _ = kabsch(P[:, stable], target, weights=w, scale=True)
            aligned = transform_points(T, P)
            mean = aligned.mean(0)
            T_ref, _ = kabsch(mean[stable], ref[stable], weights=stable_weights, scale=True)
            mean = transform_points(T_ref, mean)
            target = np.repeat(mean[stable][None], F, 0)
        aligned = transform_points(T_ref, aligned)
        residual = (aligned - mean).reshape(F, -1)
        _, sv, vt = np.linalg.svd(residual, full_matrices=False)
        var = sv ** 2
        if var.sum() <= 1e-18:
            raise InputError("face model from clip: the landmarks do not change over the clip; "
                             "there is no expression to model")
        share = np.cumsum(var) / var.sum()
        C = int(min(max_components, np.searchsorted(share, explained_variance - 1e-12) + 1,
                    F - 1 if F > 1 else 1))
        std = sv[:C] / np.sqrt(F)  # codes of the clip get unit variance
        basis = (std[:, None] * vt[:C]).reshape(C, -1, 3)
        # sign convention: the largest entry of each component is positive (deterministic)
        flip = np.sign(basis.reshape(C, -1)[np.arange(C), np.abs(basis.reshape(C, -1)).argmax(1)])
        return cls(mean=mean, expression_basis=basis * flip[:, None, None], stable=stable,
                   stable_weights=stable_weights, layout=layout)

    @classmethod
    def from_track(cls, track, max_components: int = 16,
                   explained_variance: float = 0.999) -> "FaceModel":
        """:meth:`from_clip` on a ``LandmarkTrack`` with 3-D landmarks and its layout."""
        if track.points_3d is None:
            raise InputError("the landmark source gives no 3-D landmarks to build a face model "
                             "from; set pose.face_model=<model.npz>")
        layout = track.layout
        return cls.from_clip(track.points_3d, layout.stable, layout.reference,
                             max_components=max_components,
                             explained_variance=explained_variance,
                             stable_weights=layout.stable_weights, layout=layout.name)

    def scene_aabb(self, hair: float = 0.45, neck: float = 0.6, back: float = 1.1,
                   side: float = 0.2) -> np.ndarray:
        """Head-frame box ``[xmin, ymin, zmin, xmax, ymax, zmax]`` around head, hair and neck,
        grown from the identity landmarks' extent: ``hair`` / ``neck`` of the face height above
        / below, ``back`` of the face width behind the face, ``side`` of it left and right."""
        p = self.identity_shape()
        lo, hi = p.min(0), p.max(0)
        height, width = hi[1] - lo[1], hi[0] - lo[0]
        return np.array([lo[0] - side * width, lo[1] - hair * height, lo[2] - 0.1 * width,
                         hi[0] + side * width, hi[1] + neck * height, hi[2] + back * width])

