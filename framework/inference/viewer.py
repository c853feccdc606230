"""The interactive viewer (``task=view``): orbit a trained avatar in the browser, on viser.

viser (the library nerfstudio's viewer is built on) serves the page and reports each browser
tab's camera; the avatar is rendered from that camera and sent back as the scene's background
image. As in nerfstudio's viewer, a change (camera or expression) is answered at once at
``preview_size`` and the view is refined to ``size`` once nothing has changed for
``settle_s``, so orbiting stays responsive on a CPU.

viser reports a camera as its pose in the world with OpenCV axes (x right, y down, z forward)
and a vertical field of view; the world here is the head frame, so the pose is the renderer's
``camera_to_head`` as it is (docs/capture.md).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch

from framework.inference.live import to_u8

#: the head frame's up (docs/capture.md): the viewer's orbit keeps it up
HEAD_UP = (0.0, -1.0, 0.0)
#: the sliders' range, in standard deviations of the training codes (the code is normalised)
SLIDER_RANGE = 3.0


def render_tab_view(renderer, K, camera_to_head, height: int, width: int, code: torch.Tensor
                    ) -> Dict[str, torch.Tensor]:
    """One view through the inference renderer (the options of ``inference.*``)."""
    device = renderer.graph.aabb.device
    return renderer.render_view(torch.as_tensor(K, dtype=torch.float32, device=device),
                                torch.as_tensor(camera_to_head, dtype=torch.float32,
                                                device=device),
                                height, width, renderer.prepare(code))


def viser_camera(wxyz: Sequence[float], position: Sequence[float], fov_y: float,
                 aspect: float, height: int) -> Tuple[np.ndarray, np.ndarray, int, int]:
    """``(K, camera_to_head, height, width)`` of a viser camera (world = head frame, OpenCV
    axes, vertical fov in radians), rendered ``height`` pixels high at the tab's aspect."""
    from scipy.spatial.transform import Rotation

    width = max(1, round(height * aspect))
    f = 0.5 * height / math.tan(fov_y / 2.0)
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    c2h = np.eye(4)
    w, x, y, z = wxyz
    c2h[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    c2h[:3, 3] = position
    return K, c2h, height, width


class RenderSchedule:
    """When to render one tab's view, and how high: a change renders a preview at once; a view
    unchanged for ``settle_s`` is refined once to ``size``. Not thread-safe (the viewer locks)."""

    def __init__(self, preview: int, size: int, settle_s: float):
        self.preview, self.size, self.settle_s = preview, size, settle_s
        self._pending, self._refined, self._changed_at = False, True, -math.inf  # until a change

    def changed(self, now: float) -> None:
        self._pending, self._changed_at = True, now

    def next(self, now: float) -> Optional[int]:
        """The height to render now, or None (nothing to do)."""
        if self._pending:
            self._pending, self._refined = False, self.preview >= self.size
            return self.preview
        if not self._refined and now - self._changed_at >= self.settle_s:
            self._refined = True
            return self.size
        return None

    def due_in(self, now: float) -> Optional[float]:
        """Seconds until ``next`` has work without a new change (None: never)."""
        if self._pending:
            return 0.0
        if self._refined:
            return None
        return max(0.0, self._changed_at + self.settle_s - now)


@dataclass
class ViewRender:
    """One render sent to a tab: what the GUI shows and the task reports."""

    height: int
    width: int
    ms: float
    samples_per_ray: float
    camera_to_head: np.ndarray


class Viewer:
    """A viser server showing ``avatar``: per tab its own camera; the expression and the GUI
    are shared. The round table is ``render.*``'s; ``clip_codes`` are the training clip's
    normalised codes ``[N, C]`` for the scrubber (None: no scrubber)."""

    def __init__(self, avatar, renderer, render_opts, clip_codes: Optional[torch.Tensor], opts):
        import viser

        from framework.geometry.cameras import table_seats

        self.avatar, self.renderer, self.clip_codes, self.opts = avatar, renderer, clip_codes, opts
        self.seats = [c2h for _, c2h in table_seats(render_opts, opts.size)]
        self.renders, self.tabs_seen = 0, 0
        self.last: Dict[int, ViewRender] = {}  # per tab id
        dim = avatar.graph.code_dim
        self._code = clip_codes[0].clone() if clip_codes is not None \
            else torch.zeros(dim, device=avatar.device)
        self._lock = threading.Lock()
        self._wake, self._stop = threading.Event(), threading.Event()
        self._tabs: Dict[int, Tuple[object, RenderSchedule]] = {}
        self._playing, self._next_tick, self._frame = False, 0.0, 0

        self.server = viser.ViserServer(host=opts.host, port=opts.port, label="Roundtable",
                                        verbose=False)
        # the page's share button would open a tunnel through viser's public relay: never
        self.server.request_share_url = lambda *_, **__: None
        self.server.scene.set_up_direction(HEAD_UP)
        cam = self.server.initial_camera  # where the webcam is: facing the subject
        cam.position = (0.0, -render_opts.seat_height, -render_opts.table_radius)
        cam.look_at, cam.up = (0.0, 0.0, 0.0), HEAD_UP
        cam.fov = math.radians(render_opts.fov)
        self._build_gui(dim)
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._disconnected)
        self._thread = threading.Thread(target=self._loop, name="roundtable-viewer", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.server.get_port()}/"

    def stop(self) -> None:
        """Stop rendering and the server; joins the render thread."""
        self._stop.set()
        self._wake.set()
        self._thread.join()
        self.server.stop()

    # -- GUI
    def _build_gui(self, dim: int) -> None:
        gui = self.server.gui
        self._readout = gui.add_markdown("waiting for a render ...")
        labels = [str(k) for k in range(1, len(self.seats) + 1)]
        seat = gui.add_button_group("jump to seat", labels)
        seat.on_click(lambda event: self._jump(event.client, int(event.target.value)))
        with gui.add_folder("Expression"):
            self._sliders = []
            for i in range(min(self.opts.sliders, dim)):
                slider = gui.add_slider(f"code {i}", -SLIDER_RANGE, SLIDER_RANGE, 0.01,
                                        _on_slider(self._code[i]))
                slider.on_update(lambda event, i=i: self._slid(event, i))
                self._sliders.append(slider)
            if self.clip_codes is not None and len(self.clip_codes) > 1:
                self._scrubber = gui.add_slider("training frame", 0, len(self.clip_codes) - 1,
                                                1, 0)
                self._scrubber.on_update(self._scrubbed)
                gui.add_checkbox("play", False).on_update(self._toggled)

    def _jump(self, client, seat: int) -> None:
        """Put the tab's camera on round-table seat ``seat`` (1-based), looking at the head."""
        c2h = np.asarray(self.seats[seat - 1], dtype=np.float64)
        with client.atomic():
            client.camera.up_direction = HEAD_UP
            client.camera.position = tuple(c2h[:3, 3])
            client.camera.look_at = (0.0, 0.0, 0.0)

    def _slid(self, event, i: int) -> None:
        if event.client is None:  # the viewer's own update (scrubber, playback)
            return
        with self._lock:
            self._code[i] = float(event.target.value)
        self._changed()

    def _scrubbed(self, event) -> None:
        if event.client is not None:
            self._show_frame(int(event.target.value))

    def _toggled(self, event) -> None:
        with self._lock:
            self._playing, self._next_tick = bool(event.target.value), time.monotonic()
        self._wake.set()

    def _show_frame(self, frame: int) -> None:
        """Set the expression to training frame ``frame`` and the sliders to match."""
        with self._lock:
            self._frame = frame
            self._code = self.clip_codes[frame].clone()
        for i, slider in enumerate(self._sliders):
            slider.value = _on_slider(self._code[i])
        self._changed()

    # -- tabs
    def _connected(self, client) -> None:
        schedule = RenderSchedule(self.opts.preview_size, self.opts.size, self.opts.settle_s)
        schedule.changed(time.monotonic())  # its first view
        with self._lock:
            self._tabs[client.client_id] = (client, schedule)
            self.tabs_seen += 1
        client.camera.on_update(lambda _: self._changed(client.client_id))
        self._wake.set()

    def _disconnected(self, client) -> None:
        with self._lock:
            self._tabs.pop(client.client_id, None)
            self.last.pop(client.client_id, None)

    def _changed(self, client_id: Optional[int] = None) -> None:
        """A tab's camera moved (``client_id``) or the expression changed (every tab)."""
        now = time.monotonic()
        with self._lock:
            for tab_id, (_, schedule) in self._tabs.items():
                if client_id is None or tab_id == client_id:
                    schedule.changed(now)
        self._wake.set()

    # -- the render thread
    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            now = time.monotonic()
            self._advance(now)
            with self._lock:
                jobs = [(client, schedule.next(now)) for client, schedule in self._tabs.values()]
                code = self._code.clone()
            for client, height in jobs:
                if height is not None:
                    self._show(client, height, code)
            self._wake.wait(self._timeout(time.monotonic()))

    def _advance(self, now: float) -> None:
        """Playback: the next training frame when its tick is due."""
        with self._lock:
            due = self._playing and now >= self._next_tick
            if due:
                self._next_tick = max(self._next_tick + 1.0 / self.opts.fps, now)
                frame = (self._frame + 1) % len(self.clip_codes)
        if due:
            self._scrubber.value = frame
            self._show_frame(frame)

    def _timeout(self, now: float) -> Optional[float]:
        with self._lock:
            waits = [w for w in (r.due_in(now) for _, r in self._tabs.values()) if w is not None]
            if self._playing:
                waits.append(max(0.0, self._next_tick - now))
        return min(waits) if waits else None

    def _show(self, client, height: int, code: torch.Tensor) -> None:
        camera = client.camera
        aspect = camera.image_width / max(camera.image_height, 1)
        K, c2h, h, w = viser_camera(camera.wxyz, camera.position, camera.fov, aspect, height)
        start = time.perf_counter()
        out = render_tab_view(self.renderer, K, c2h, h, w, code)
        ms = 1000.0 * (time.perf_counter() - start)
        with self._lock:
            if client.client_id not in self._tabs:  # the tab closed while it rendered
                return
        client.scene.set_background_image(to_u8(out["rgb"]), format="jpeg", jpeg_quality=90)
        done = ViewRender(h, w, ms, float(out["samples_per_ray"].mean()), c2h)
        self.last[client.client_id] = done
        self.renders += 1
        quality = "refined" if height >= self.opts.size else "preview"
        self._readout.content = (f"**{done.ms:.0f} ms** per frame · "
                                 f"**{done.samples_per_ray:.1f}** samples per ray · "
                                 f"{w}×{h} ({quality})")


def _on_slider(value) -> float:
    """A code value as a slider shows it (the slider's range holds nearly every code)."""
    return float(np.clip(float(value), -SLIDER_RANGE, SLIDER_RANGE))


def clip_codes(avatar) -> Optional[torch.Tensor]:
    """The training clip's normalised codes ``[N, C]``, or None when its dataset is gone."""
    from framework.core.errors import RoundtableError

    try:
        codes = avatar.training_dataset().expressions()
    except RoundtableError:
        return None
    return avatar.normalise(torch.from_numpy(np.asarray(codes, dtype=np.float32)))
