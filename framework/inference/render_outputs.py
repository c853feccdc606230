"""Novel views of a trained avatar to files: the round-table seats (PNG), a turntable, a
camera path and an expression interpolation (MP4), with the ``render.*`` options; used by
``task=render`` and ``task=main``.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import List, Tuple

import numpy as np
import torch

from framework.core.errors import ConfigError, InputError
from framework.core.jsonread import read_json


def codes_from_dataset(avatar, frames: List[int]) -> List[torch.Tensor]:
    """The raw expression codes of the training dataset's ``frames`` (ids)."""
    dataset = avatar.training_dataset()
    ids = {int(i): k for k, i in enumerate(dataset.ids())}
    missing = [f for f in frames if f not in ids]
    if missing:
        raise ConfigError(f"render: frames {missing} are not in the dataset; it has ids "
                          f"{min(ids)}..{max(ids)}")
    codes = dataset.expressions()
    return [torch.from_numpy(codes[ids[f]]) for f in frames]


def code_from_file(path: str, dim: int) -> torch.Tensor:
    """A raw ``dim``-value expression code from a ``.npy`` or ``.json`` file, checked."""
    file = Path(path)
    if not file.is_file():
        raise InputError(f"expression file {file} does not exist")
    try:
        values = np.load(file, allow_pickle=False) if file.suffix == ".npy" \
            else np.asarray(read_json(file, "expression file"), dtype=np.float32)
    except InputError:
        raise
    except Exception as err:
        raise InputError(f"expression file {file} cannot be read: {err}") from None
    values = np.asarray(values, dtype=np.float32).reshape(-1)
    if values.shape != (dim,) or not np.isfinite(values).all():
        raise InputError(f"expression file {file}: expected {dim} finite values, got "
                         f"{values.shape[0]}")
    return torch.from_numpy(values)


def camera_path_cameras(path: str) -> List[Tuple[np.ndarray, np.ndarray]]:
    """``(K, camera_to_head)`` of each entry of a camera-path ``.json`` file, checked."""
    file = Path(path)
    if not file.is_file():
        raise InputError(f"camera path {file} does not exist")
    from framework.data.dataset import check_camera

    entries = read_json(file, "camera path")
    if not isinstance(entries, list) or not entries or \
            not all(isinstance(e, dict) for e in entries):
        raise InputError(f"camera path {file}: expected a JSON list of {{'intrinsics': 3x3, "
                         "'camera_to_head': 4x4}}")
    cams = []
    for i, entry in enumerate(entries):
        try:
            T, K = check_camera(entry.get("camera_to_head"), entry.get("intrinsics"),
                                f"camera path {file}: [{i}]")
        except (TypeError, ValueError) as err:
            raise InputError(f"camera path {file}: [{i}] is not a camera ({err})") from None
        cams.append((K.astype(np.float32), T.astype(np.float32)))
    return cams


def turntable(n: int, degrees: float, distance: float, height: float, fov: float, size: int):
    """Cameras on an arc of ``degrees`` around the head at ``distance``, looking at its centre."""
    from framework.geometry.cameras import intrinsics_from_fov, look_at

    K = intrinsics_from_fov(fov, size, size)
    cams = []
    for k in range(n):
        a = math.radians(-degrees / 2 + degrees * k / max(n - 1, 1))
        eye = np.array([distance * math.sin(a), -height, -distance * math.cos(a)])
        cams.append((K, look_at(eye, np.zeros(3))))
    return cams


#: A lower bound of one rendered pixel's memory: its ray (origin, direction, bounds) and its
#: outputs (colour, depth, opacity, samples), 16 float32 values.
PIXEL_BYTES = 16 * 4


def check_render_size(cfg) -> None:
    """Refuse a ``render.size`` whose views memory cannot hold, before the checkpoint loads."""
    from framework.core.config import device_of
    from framework.core.memory import require_memory

    size = cfg.render.size
    require_memory(f"render.size={size}", float(size) ** 2 * PIXEL_BYTES,
                   f"{PIXEL_BYTES} bytes per pixel of a {size}x{size} view", device_of(cfg))


def render_all(avatar, renderer, opts, output_dir: Path):
    """Render and write every output ``opts`` (``render.*``) asks for; their frame counts and
    the ms per seat view."""
    from framework.data.video_writer import write_mp4
    from framework.geometry.cameras import table_seats
    from framework.core.images import write_png

    dim = avatar.graph.code_dim
    code = (code_from_file(opts.expression_file, dim) if opts.expression_file
            else codes_from_dataset(avatar, [opts.expression_frame])[0])
    code = avatar.normalise(code)
    device, size = avatar.device, opts.size

    frame = renderer.prepare(code)

    def view(K, c2h, c=None):
        out = renderer.render_view(torch.as_tensor(K, dtype=torch.float32, device=device),
                                   torch.as_tensor(c2h, dtype=torch.float32, device=device),
                                   size, size, frame if c is None else renderer.prepare(c))
        return out["rgb"]

    def u8(image):
        return (image.clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)

    seats = table_seats(opts, size)
    start = time.perf_counter()
    seat_views = [view(K, c2h) for K, c2h in seats]
    ms_per_view = 1000 * (time.perf_counter() - start) / len(seats)
    for k, image in enumerate(seat_views, start=1):
        write_png(output_dir / f"seat_{k}.png", image)
    write_png(output_dir / "seats.png", torch.cat(seat_views, dim=1))

    frames = [u8(view(K, c2h)) for K, c2h in turntable(
        opts.turntable_frames, opts.turntable_degrees, opts.table_radius, opts.seat_height,
        opts.fov, size)]
    write_mp4(output_dir / "turntable.mp4", frames, opts.fps)
    outputs = {"seat_views": len(seats), "turntable_frames": len(frames)}
    if opts.camera_path:
        outputs["path_frames"] = write_mp4(output_dir / "path.mp4", (
            u8(view(K, c2h)) for K, c2h in camera_path_cameras(opts.camera_path)), opts.fps)
    if len(opts.interpolate_frames) >= 2:
        keys = [avatar.normalise(c) for c in codes_from_dataset(avatar, list(opts.interpolate_frames))]
        steps = max(opts.turntable_frames // (len(keys) - 1), 2)
        K, c2h = seats[len(seats) // 2]
        codes = [a + (b - a) * t for a, b in zip(keys[:-1], keys[1:])
                 for t in torch.linspace(0, 1, steps)]
        outputs["interpolation_frames"] = write_mp4(
            output_dir / "interpolation.mp4", (u8(view(K, c2h, c)) for c in codes), opts.fps)
    print(f"round-table views: {output_dir / 'seats.png'}; turntable: "
          f"{output_dir / 'turntable.mp4'}")
    return {**outputs, "ms_per_view": ms_per_view}
