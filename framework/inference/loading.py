"""Loading an avatar for an inference task: the configured device, radiance backend and
renderer options (``inference.*``), and the ``avatar=<file>`` a task needs."""

from __future__ import annotations

from pathlib import Path

from framework.core.config import inference_options
from framework.core.errors import ConfigError
from framework.rendering.avatar import Avatar, load_avatar
from framework.rendering.renderer import Renderer


def avatar_path(cfg) -> str:
    """The ``avatar=<file>`` a task needs, or a one-line error saying how to give it."""
    if not cfg.avatar:
        raise ConfigError(f"task={cfg.task.name} needs avatar=<checkpoint.pt or baked.pt>")
    return str(cfg.avatar)


def load_for_inference(path: "str | Path", cfg) -> "tuple[Avatar, Renderer]":
    """``load_avatar`` on the configured device with the configured radiance backend
    (``inference.backend=onnx inference.onnx_model=<export dir>`` swaps in ONNX Runtime), and
    its renderer with the ``inference.*`` options: what every inference task renders with."""
    from framework.core.config import device_of
    from framework.inference.onnx_export import use_backend

    options = inference_options(cfg)
    avatar = load_avatar(path, device_of(cfg))
    use_backend(avatar, options)
    return avatar, avatar.renderer(options)
