"""``refiner=none|pose|pose_expression|full``: per-frame corrections trained with the field.

- *pose*: a per-frame se(3) correction ``camera_to_head' = exp(xi) camera_to_head`` (the head
  frame's rotation about its own origin and a translation in metres: a head-pose error, which
  is what the tracker makes), zero-initialised, with its own learning rate and an L2 prior
  (nerfstudio's camera optimizer, NeRF--, BARF);
- *expression*: a per-frame offset of the (normalised) code, with an L2 prior towards the
  tracked code;
- *appearance*: a per-frame colour affine ``A rgb + b`` of the avatar's pixels (exposure and
  white-balance drift), with an L2 prior towards the identity.

Every correction is used zero-mean over the clip (each frame's minus the clip's mean), so the
corrections cannot drift the head frame, the code space or the colours as a whole: "no
correction" is the clip's mean, which is what held-out frames, seats and live frames render.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List

import torch
from torch import nn

from framework.core.contracts import Refiner
from framework.core.registry import ComponentConfig, register
from framework.core.ranges import above, at_least, check_ranges


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """``[N, 6]`` (rotation vector, translation) -> ``[N, 4, 4]``: the exp map of se(3)
    (kornia's, whose gradient is exact at zero)."""
    from kornia.geometry.liegroup import Se3

    return Se3.exp(torch.cat([xi[:, 3:], xi[:, :3]], dim=1)).matrix()


@register("refiner", "none")
class NoRefiner(Refiner):
    """No per-frame correction: the tracker's cameras and codes, one appearance."""

    corrects = False

    @dataclass
    class Config(ComponentConfig):
        pass

    def __init__(self, cfg: Config, frames: int, code_dim: int):
        super().__init__()

    def cameras(self, frame, camera_to_head):
        return camera_to_head

    def codes(self, frame, codes):
        return codes

    def appearance(self, frame, rgb, opacity, background):
        return rgb

    def prior_loss(self):
        return torch.zeros(())

    def param_groups(self, lr: float) -> List[Dict[str, Any]]:
        return []


class PerFrameRefiner(Refiner):
    """Per-frame pose, expression-offset and colour-affine corrections (each switchable; the
    registered names below are its three useful combinations)."""

    @dataclass
    class Config(ComponentConfig):
        #: correct each training frame's camera (a rotation and translation delta).
        pose: bool = True
        #: correct each training frame's expression code (an offset).
        expression: bool = False
        #: correct each training frame's colour (an affine A x + b).
        appearance: bool = False
        #: learning rates relative to ``train.lr``.
        pose_lr: float = 0.02
        #: the code offsets' learning rate, relative to ``train.lr``.
        expression_lr: float = 0.1
        #: the colour affines' learning rate, relative to ``train.lr``.
        appearance_lr: float = 0.1
        #: L2 prior weights: on the rotation (rad^2) + translation (in cm^2), on the code
        #: offset (normalised units^2), on ``A - I`` and ``b``.
        pose_prior: float = 1e-3
        #: L2 prior weight on the code offset (normalised units^2).
        expression_prior: float = 1e-2
        #: L2 prior weight on ``A - I`` and ``b``.
        appearance_prior: float = 1e-2
        #: corrections are used zero-mean over the clip (training); a test-time fit of one
        #: held-out frame (framework/inference/test_time_fit.py) uses them as they are.
        zero_mean: bool = True
        #: training step from which the corrections learn: before it the field is too rough
        #: for its gradient to say where a camera should move (BARF's coarse-to-fine).
        start_step: int = 100

        def __post_init__(self) -> None:
            check_ranges("refiner", self, pose_lr=above(0), expression_lr=above(0),
                         appearance_lr=above(0), pose_prior=at_least(0),
                         expression_prior=at_least(0), appearance_prior=at_least(0),
                         start_step=at_least(0))

    def __init__(self, cfg: Config, frames: int, code_dim: int):
        super().__init__()
        self.cfg = cfg
        self.xi = nn.Parameter(torch.zeros(frames, 6), requires_grad=cfg.pose)
        self.code_offset = nn.Parameter(torch.zeros(frames, code_dim),
                                        requires_grad=cfg.expression)
        self.affine = nn.Parameter(torch.zeros(frames, 3, 4), requires_grad=cfg.appearance)

    def _centred(self, p: torch.Tensor) -> torch.Tensor:
        return p - p.mean(0, keepdim=True) if self.cfg.zero_mean else p

    def pose_corrections(self) -> torch.Tensor:
        """se(3) corrections ``[F, 6]`` (rotation vector, translation in metres), zero-mean."""
        return self._centred(self.xi)

    def cameras(self, frame, camera_to_head):
        if not self.cfg.pose:
            return camera_to_head
        return se3_exp(self.pose_corrections()).to(camera_to_head)[frame] @ camera_to_head

    def codes(self, frame, codes):
        if not self.cfg.expression:
            return codes
        return codes + self._centred(self.code_offset)[frame]

    def appearance(self, frame, rgb, opacity, background):
        if not self.cfg.appearance:
            return rgb
        affine = self._centred(self.affine)[frame]
        bg = (1.0 - opacity)[:, None] * background
        avatar = rgb - bg  # premultiplied: the colour the avatar contributes
        corrected = avatar + (affine[:, :, :3] @ avatar[:, :, None]).squeeze(-1) + \
            opacity[:, None] * affine[:, :, 3]
        return corrected + bg

    def prior_loss(self):
        cfg, loss = self.cfg, self.xi.new_zeros(())
        if cfg.pose:
            xi = self.pose_corrections()
            loss = loss + cfg.pose_prior * (xi[:, :3].pow(2).sum(1) +
                                            (100.0 * xi[:, 3:]).pow(2).sum(1)).mean()
        if cfg.expression:
            loss = loss + cfg.expression_prior * self._centred(
                self.code_offset).pow(2).sum(1).mean()
        if cfg.appearance:
            loss = loss + cfg.appearance_prior * self._centred(
                self.affine).pow(2).sum((1, 2)).mean()
        return loss

    def param_groups(self, lr: float) -> List[Dict[str, Any]]:
        cfg = self.cfg
        groups = [(cfg.pose, self.xi, cfg.pose_lr), (cfg.expression, self.code_offset,
                                                      cfg.expression_lr),
                  (cfg.appearance, self.affine, cfg.appearance_lr)]
        return [{"params": [p], "lr": lr * scale, "start_step": cfg.start_step}
                for on, p, scale in groups if on]

    @torch.no_grad()
    def summary(self) -> Dict[str, Any]:
        xi = self.pose_corrections()
        out: Dict[str, Any] = {}
        if self.cfg.pose:
            out["rotation_deg"] = torch.rad2deg(xi[:, :3].norm(dim=1))
            out["translation_mm"] = 1e3 * xi[:, 3:].norm(dim=1)
        if self.cfg.expression:
            out["code_offset"] = self._centred(self.code_offset).norm(dim=1)
        if self.cfg.appearance:
            a = self._centred(self.affine)
            out["gain"] = 1.0 + a[:, :, :3].diagonal(dim1=1, dim2=2).mean(1)
            out["offset"] = a[:, :, 3].mean(1)
        return out


@register("refiner", "pose")
class PoseRefiner(PerFrameRefiner):
    """Per-frame se(3) camera corrections."""

    @dataclass
    class Config(PerFrameRefiner.Config):
        pass


@register("refiner", "pose_expression")
class PoseExpressionRefiner(PerFrameRefiner):
    """Per-frame camera corrections and expression-code offsets."""

    @dataclass
    class Config(PerFrameRefiner.Config):
        expression: bool = True


@register("refiner", "full")
class FullRefiner(PerFrameRefiner):
    """Per-frame camera, expression-code offset and colour affine (exposure, white balance)."""

    @dataclass
    class Config(PerFrameRefiner.Config):
        expression: bool = True
        appearance: bool = True
