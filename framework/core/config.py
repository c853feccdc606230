"""The top-level config schema (``conf/config.yaml`` is composed onto it).

Component slots (``encoder``, ``deformer``, ``sampler``, ``field``, ``pose``, ``task``, ``data``)
are typed ``Any`` here: each option brings its own schema from the registry (see
``framework/core/registry.py``), which avoids Hydra's "X is not a subclass of Y" merge errors when a
slot switches between options. Sections that belong to a stage of the pipeline are typed here, so
``train.steps=abc`` fails at composition naming the key.
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as default
from typing import Any, Dict, List, Optional

from omegaconf import DictConfig

from framework.core.errors import ConfigError
from framework.core.ranges import (Rule, above, at_least, check_ranges, colour, each,
                                   one_of, optional, within)


@dataclass
class TrainConfig:
    """The train task's options (``train.*``)."""

    #: dataset directory written by ``task=preprocess``; the main job fills it in.
    dataset: Optional[str] = None
    #: where checkpoints are written (and read with ``resume``); null: ``<run dir>/checkpoint.pt``.
    checkpoint: Optional[str] = None
    #: continue the checkpoint at ``checkpoint`` (its step, optimiser and schedule).
    resume: bool = False
    #: replace a checkpoint already at ``checkpoint`` with a new run (without it, or ``resume``,
    #: a run that finds one there is refused before any work).
    overwrite: bool = False
    #: optimisation steps, a cap: the main job's 3-minute ``max_seconds`` ends training first
    #: (a splat field makes ~20 steps a second), and the learning rate's decay is set by
    #: ``lr_decay_steps``, not by the cap (0: none, e.g. a bake without distillation,
    #: ``bake.distil.steps=0``).
    steps: int = 20000
    #: wall-clock budget in seconds (0: none); training stops at whichever budget ends first.
    max_seconds: float = 180.0
    #: rays per training step (a ray field; a splat field trains on ``images_per_step``).
    batch_rays: int = 1024
    #: share of each batch drawn from (dilated) foreground pixels; the rest uniformly.
    foreground_fraction: float = 0.75
    #: frames each batch is drawn from (0: all): few distinct codes per step keep a node-based
    #: deformer's per-code network evaluations cheap.
    frames_per_batch: int = 8
    #: the optimiser's (Adam) starting learning rate.
    lr: float = 1e-2
    #: learning rate at the last step relative to ``lr`` (exponential decay).
    lr_final_ratio: float = 0.1
    #: the step at which the decay reaches ``lr_final_ratio`` and stops (0: ``steps``): a
    #: time-budgeted run's schedule need not depend on how many steps the budget allows.
    lr_decay_steps: int = 2000
    #: a splat field (``field=gaussians``) trains on whole frames: this many per step.
    images_per_step: int = 1
    #: a splat field's loss is ``(1 - w) L1 + w (1 - SSIM)`` (3DGS's 0.2); rays have no
    #: neighbourhood for SSIM, so a ray field's loss stays the MSE.
    ssim_weight: float = 0.2
    #: weight of the opacity-vs-mask loss (background rays learn to be empty).
    mask_weight: float = 0.1
    #: composite colour behind the avatar (targets are composited onto it through the mask).
    background: List[float] = default(default_factory=lambda: [0.0, 0.0, 0.0])
    #: weight of the face-surface prior (framework/training/face_prior.py): each ray that hits
    #: the frame's fitted face model keeps its weights within ``face_prior_tolerance`` metres
    #: of that surface (0: off; real clips only, the landmarks must be MediaPipe's mesh). On by
    #: measurement: docs/results.md, 2026-12-16.
    face_prior: float = 1e-3
    #: metres from the fitted face surface within which the face prior leaves the weights free.
    face_prior_tolerance: float = 0.005
    #: the same prior from the round table's other seats: each frame's camera turned about the
    #: head's vertical axis by these yaws (degrees; [] off) sees the frame's face model, and
    #: ``face_prior_seat_rays`` of those rays per step keep their weights at it (geometry only:
    #: framework/training/face_prior.py SeatDepthRays). The default table's seats, on by
    #: measurement (the +-60 deg seats of both real clips show a profile instead of a wall):
    #: docs/results.md, 2026-12-18.
    face_prior_seats: List[float] = default(default_factory=lambda: [-60.0, -30.0, 30.0, 60.0])
    #: rays per step of the seat prior (``face_prior_seats``).
    face_prior_seat_rays: int = 512
    #: a splat field's face-surface prior (``field=gaussians``): on each step's frame and one
    #: of its turned seat views, where the face model is seen, the rendered depth within
    #: ``face_prior_tolerance`` of it and the opacity at 1 (framework/training/face_prior.py
    #: ``face_surface_loss``; per pixel, not per sample, so its own weight; 0: off).
    splat_face_prior: float = 0.1
    #: the occupancy grid never occupies a cell outside the train masks' visual hull
    #: (framework/geometry/carving.py, carved once at the start): no density, so no floater and
    #: no sample, where some training view saw background.
    carve: bool = False
    #: weight of mip-NeRF 360's distortion loss (framework/training/distortion.py; distances
    #: in units of the scene box's diagonal): weights gathered into one short interval per ray,
    #: against floaters and soft density (0: off).
    distortion: float = 0.0
    #: weight of the entropy of each ray's weights (framework/training/ray_entropy.py): one
    #: sharp surface per ray instead of a soft shell, so inference stops after fewer samples
    #: (0: off).
    weight_entropy: float = 0.0
    #: share of training rays mirrored about the head's sagittal plane (x = 0) with the same
    #: colour and code: a clip turning one way teaches the other (0: off).
    mirror: float = 0.0
    #: expression codes whose maximum density the occupancy grid keeps.
    occupancy_codes: int = 4
    #: steps between held-out scores in the training log.
    val_every: int = 250
    #: steps between checkpoints (a killed run resumes from the last).
    checkpoint_every: int = 250
    #: steps between progress-bar updates of loss, PSNR and samples per ray.
    log_every: int = 10
    #: rays per chunk when rendering whole images (memory bound).
    chunk: int = 16384
    #: the compositor's implementation: ``warp`` (fused kernel, forward + backward) or
    #: ``torch`` (the reference); the hash encoder has its own ``encoder.kernels``.
    kernels: str = "warp"

    def __post_init__(self) -> None:
        check_ranges("train", self, steps=at_least(0), batch_rays=at_least(1), lr=above(0),
                     max_seconds=at_least(0), foreground_fraction=within(0, 1),
                     frames_per_batch=at_least(0), lr_final_ratio=within(0, 1, low_open=True),
                     lr_decay_steps=at_least(0), images_per_step=at_least(1),
                     ssim_weight=within(0, 1),
                     mask_weight=at_least(0), occupancy_codes=at_least(1),
                     face_prior=at_least(0), mirror=within(0, 1), distortion=at_least(0),
                     splat_face_prior=at_least(0),
                     weight_entropy=at_least(0),
                     face_prior_tolerance=within(0, 0.1, low_open=True),
                     face_prior_seats=each(within(-90, 90)), face_prior_seat_rays=at_least(1),
                     val_every=at_least(1), checkpoint_every=at_least(1),
                     log_every=at_least(1), chunk=at_least(1), kernels=one_of(KERNELS),
                     background=colour())


#: the refiner of a run that learns no per-frame corrections (a distillation, a checkpoint
#: that names none): ``conf/config.yaml``'s default
NO_REFINER = "none"

#: radiance backends: the torch modules, or ONNX Runtime on an export (task=export)
BACKENDS = ("torch", "onnx")
#: implementations of the hot loops: fused Warp kernels, or the plain-torch reference (the one
#: list; ``framework/kernels`` checks against it too)
KERNELS = ("torch", "warp")


@dataclass
class InferenceConfig:
    """How every inference task renders a view (``inference.*``): evaluate, render, stream,
    bench, view and serve -- and ``bench/realtime.py`` -- read this one section, so what a
    benchmark measures is what a user runs (framework/rendering/renderer.py)."""

    #: cast rays only inside the projection of the occupied box (exact: the same image).
    cull: bool = True
    #: sample a non-rigid avatar's warp once per frame on a lattice around the occupied cells
    #: and interpolate it per sample (framework/geometry/warp_lattice.py; an approximation at
    #: the lattice's cell size).
    warp_grid: bool = True
    #: that lattice's cells per side over the occupancy grid's box (at most the grid's own
    #: resolution; null: the grid's own). 32 by measurement: see docs/performance.md.
    warp_grid_res: Optional[int] = 32
    #: render at 1/scale of the resolution and upsample bilinearly.
    scale: int = 1
    #: live views: cast rays only within this many pixels of the previous frame's opacity
    #: (0: every pixel of the culled view).
    mask_radius: int = 0
    #: ``torch`` (the graph's modules) or ``onnx`` (ONNX Runtime on ``onnx_model``, a directory
    #: written by ``task=export``; sampler and compositor stay torch).
    backend: str = "torch"
    #: ``backend=onnx``: the directory ``task=export`` wrote.
    onnx_model: Optional[str] = None
    #: ``warp``: fused kernels (framework/kernels/: one thread per ray marches, looks up and
    #: composites a baked field; the packed compositor); ``torch``: the plain-torch reference.
    kernels: str = "warp"
    #: rays per chunk (bounds the memory of one render call).
    chunk: int = 16384

    def __post_init__(self) -> None:
        check_ranges("inference", self, kernels=one_of(KERNELS), backend=one_of(BACKENDS),
                     scale=within(1, 16), mask_radius=at_least(0),
                     warp_grid_res=optional(within(2, 1024)), chunk=within(1, 1 << 22))


@dataclass
class EvaluateConfig:
    """The evaluate task's options (``evaluate.*``)."""

    #: dataset to evaluate on; null: the one the checkpoint was trained on.
    dataset: Optional[str] = None
    #: held-out frames / novel views to evaluate (0: all).
    max_frames: int = 6
    #: ground-truth novel views to evaluate (synthetic head; 0: all).
    max_novel_views: int = 10
    #: an avatar trained with a refiner: Adam steps of the test-time fit of each held-out
    #: frame's camera, code and colour on its left half, scored on its right half
    #: (framework/inference/test_time_fit.py; 0: off).
    test_time_fit_steps: int = 30
    #: the refiner the test-time fit learns a held-out frame's corrections with (one frame, so
    #: not zero-mean).
    test_time_fit_refiner: Dict[str, Any] = default(
        default_factory=lambda: {"name": "full", "zero_mean": False})

    def __post_init__(self) -> None:
        check_ranges("evaluate", self, max_frames=at_least(0), max_novel_views=at_least(0),
                     test_time_fit_steps=within(0, 100000))


@dataclass
class RenderConfig:
    """The render task's options (``render.*``): round-table seats, turntable, camera paths."""

    #: seats around the table, the subject's own included (views are rendered for the others).
    seats: int = 6
    #: the round table's radius, metres (the subject sits at its edge).
    table_radius: float = 0.6
    #: viewers' eye height above the subject's head centre, metres.
    seat_height: float = 0.0
    #: the seats' horizontal field of view, degrees.
    fov: float = 30.0
    #: side of the rendered square views, pixels.
    size: int = 64
    #: frames of ``turntable.mp4``, an arc of ``turntable_degrees`` around the head.
    turntable_frames: int = 16
    #: the turntable's arc, degrees (centred on the frontal view).
    turntable_degrees: float = 60.0
    #: frames per second of the written videos.
    fps: float = 12.0
    #: optional camera path: a .json list of {"camera_to_head": 4x4, "intrinsics": 3x3}.
    camera_path: Optional[str] = None
    #: expression: a dataset frame id, a .npy/.json code file, or frames to interpolate between.
    expression_frame: int = 0
    #: a .npy/.json expression code to render instead of ``expression_frame``'s.
    expression_file: Optional[str] = None
    #: dataset frame ids whose codes are interpolated between (a clip per pair; []: none).
    interpolate_frames: List[int] = default(default_factory=list)

    def __post_init__(self) -> None:
        check_ranges("render", self, seats=within(2, 64), table_radius=within(0.1, 10),
                     seat_height=within(-1, 1), fov=within(1, 170), size=within(8, 4096),
                     turntable_frames=at_least(1), turntable_degrees=within(0, 360),
                     fps=above(0), expression_frame=at_least(0),
                     interpolate_frames=each(at_least(0)))


@dataclass
class BenchConfig:
    """The bench task's options (``bench.*``): which graph renders which views, how often."""

    #: dataset whose held-out cameras and codes are rendered (for an untrained graph its masks
    #: also carve the occupancy grid); null: the checkpoint's dataset, or round-table seats.
    dataset: Optional[str] = None
    #: expression-code size of an untrained graph without a dataset.
    code_dim: int = 4
    #: timed frames (views cycle if the dataset has fewer); untimed warm-up frames before them.
    frames: int = 8
    #: untimed warm-up frames before the timed ones.
    warmup: int = 1
    #: side of the rendered square views; 0: the dataset's image size (``render.size`` for
    #: seats).
    size: int = 0
    #: rounds of the timer-overhead check (profiler off / hooks removed / on); 0: skip it.
    overhead_rounds: int = 5
    #: time the live pose estimator (``stream.pose`` on the dataset's landmarks) per frame.
    pose: bool = False

    def __post_init__(self) -> None:
        check_ranges("bench", self, frames=at_least(1), warmup=at_least(0), size=at_least(0),
                     overhead_rounds=at_least(0), code_dim=at_least(0))


@dataclass
class StreamConfig:
    """The stream task's options (``stream.*``): the live path, frame by frame (docs/stream.md).

    The round table's geometry (seats, radius, height, fov) is read from ``render.*``.
    """

    #: a video file, an image folder or a camera index ("0"); null: a synthetic clip from
    #: ``data`` (data=synthetic), whose landmarks come from the synthetic landmark source.
    source: Optional[str] = None
    #: the FaceLandmarker bundle for real video (MediaPipe on LiteRT); null: the packaged one.
    landmark_model: Optional[str] = "${oc.env:ROUNDTABLE_FACE_LANDMARKER,null}"
    #: the landmarker's face-detection confidence threshold.
    min_detection_confidence: float = 0.5
    #: the landmarker's face-presence confidence threshold (below it: ``no_face``).
    min_presence_confidence: float = 0.5
    #: stop after this many input frames; null: the whole source.
    max_frames: Optional[int] = None
    #: process every ``stride``-th input frame.
    stride: int = 1
    #: the live pose estimator (a ``pose`` registry name), fitted to each frame's landmarks
    #: with the checkpoint's face model; its camera fields (``fov_deg``, ``intrinsics``,
    #: ``expression_ridge``) are read from ``pose.*`` (training typically used another).
    pose: str = "landmark"
    #: side of each rendered seat view (pixels).
    size: int = 96
    #: seats to render (1..render.seats-1); empty: every other seat.
    views: List[int] = default(default_factory=list)
    #: also re-render the subject's own webcam view (self-reenactment, beside the input).
    own_view: bool = False
    #: seat views follow the subject's head motion relative to facing the webcam; false: the
    #: seats see the head frame fixed (only the expression moves).
    head_motion: bool = True
    #: simulate the arrival clock from the source's fps: frames that arrive while the previous
    #: one is still being processed are late. false: process every frame (offline).
    realtime: bool = True
    #: late frames are dropped (true) or rendered with the previous pose and code, skipping
    #: detection and pose (false; the pose is re-estimated at least every other frame).
    drop_late: bool = True
    #: show a window (cv2.imshow) when a display and a GUI-enabled OpenCV exist.
    window: bool = False
    #: write stream.mp4 (input | seat views).
    write_video: bool = True

    def __post_init__(self) -> None:
        check_ranges("stream", self, size=within(8, 4096), stride=at_least(1),
                     max_frames=optional(at_least(1)),
                     min_detection_confidence=within(0, 1),
                     min_presence_confidence=within(0, 1), views=each(at_least(1)))


@dataclass
class ViewConfig:
    """The view task's options (``view.*``): the interactive viser viewer (docs/live.md).

    Seats (``render.seats``, ``table_radius``, ``seat_height``) come from ``render.*``.
    """

    #: loopback unless told; the viewer has no access control of its own.
    host: str = "127.0.0.1"
    #: 0: any free port (the URL is printed either way).
    port: int = 8080
    #: rendered height once the camera has stopped (the width follows the browser's aspect).
    size: int = 224
    #: rendered height while the camera (or the expression) is moving.
    preview_size: int = 64
    #: seconds without a change before the view is refined to ``size``.
    settle_s: float = 0.3
    #: expression sliders over the code's leading dimensions (at most the code size).
    sliders: int = 8
    #: frames per second of the training clip's code playback.
    fps: float = 12.0

    def __post_init__(self) -> None:
        check_ranges("view", self, port=within(0, 65535), size=within(8, 4096),
                     preview_size=within(8, self.size), settle_s=at_least(0),
                     sliders=at_least(0), fps=above(0))


@dataclass
class ServeConfig:
    """The serve task's options (``serve.*``): the door of the WebRTC round table (docs/live.md).

    What is streamed is ``avatar`` and ``stream.*`` (source, seats, view size, late-frame policy).
    """

    #: loopback unless told; any other address needs the printed token in the URL.
    host: str = "127.0.0.1"
    #: 0: any free port (the URL is printed either way).
    port: int = 8765
    #: peers (browser tabs) at once; more are answered 503.
    max_peers: int = 4
    #: a peer not heard from (data-channel pings) for this long is closed.
    idle_timeout_s: float = 30.0
    #: one video track per seat (false: a seat is one participant's view; each track has its
    #: own bitrate) or one track with every seat side by side (true); docs/live.md measures both.
    tiled: bool = False
    #: replay a clip from its start when it ends (cameras never end).
    loop: bool = True
    #: burn each frame's number into the bottom rows of every view, for glass-to-glass latency
    #: (the page reads it back when the frame is decoded; bench/serve_latency.py turns it on).
    marker: bool = False
    #: a web avatar package (``task=export export.format=web``), or a folder of them (one per
    #: participant, named by its folder, at most 8), served beside the video path at
    #: ``/avatar``, where a WebGL2 browser renders each itself (docs/live.md); null: none.
    web_package: Optional[str] = None
    #: host the code path's relay on the same app (``POST /join``): the signed packages of
    #: ``web_package`` are the call's roster, and their owners' code packets are relayed.
    relay: bool = False
    #: send the host's own codes into the call (``stream.source``, the same source the video
    #: path reads) as this participant of ``web_package``'s table, signing with ``key`` (the
    #: ``export.signing_key`` that signed its package); null: the host only serves.
    me: Optional[str] = None
    #: ``me``'s owner key (PEM): the ``export.signing_key`` that signed its package.
    key: Optional[str] = None

    def __post_init__(self) -> None:
        check_ranges("serve", self, port=within(0, 65535), max_peers=at_least(1),
                     idle_timeout_s=above(0),
                     relay=Rule(lambda v: not v or self.web_package is not None,
                                "false without serve.web_package (the roster is its packages' "
                                "keys)"),
                     me=Rule(lambda v: v is None or (self.relay and self.key is not None),
                             "null unless serve.relay=true and serve.key=<the key that signed "
                             "that participant's package>"))


@dataclass
class JoinConfig:
    """The join task's options (``join.*``): a participant's camera into a running call
    (``task=serve serve.relay=true``; docs/live.md). What is sent is ``avatar``'s codes from
    ``stream.source``, as the host's ``serve.me`` sends its own."""

    #: the call's address as task=serve printed it (``http://host:port/``, off loopback with
    #: its ``?token=...``).
    url: Optional[str] = None
    #: who you are at the table: your package's folder name in the host's table.
    me: Optional[str] = None
    #: your owner key: the ``export.signing_key`` that signed your package.
    key: Optional[str] = None
    #: replay a clip from its start when it ends (cameras never end).
    loop: bool = True


@dataclass
class ExportConfig:
    """The export task's options (``export.*``): the trained field as ONNX (framework/inference/onnx_export.py)."""

    #: ``onnx`` (the radiance function) or ``web`` (a baked avatar's web package for the
    #: browser path, framework/inference/web/package.py).
    format: str = "onnx"
    #: directory to write; null: ``<run dir>/onnx`` (``<run dir>/web`` for ``format=web``).
    output: Optional[str] = None
    #: ``format=web``: the owner's Ed25519 key (PEM; made there when absent) that signs the
    #: package, with the consent record of ``owner`` and ``source_clip`` (its SHA-256).
    signing_key: Optional[str] = None
    #: ``format=web`` with ``signing_key``: the name of the person the avatar shows (the consent
    #: record).
    owner: Optional[str] = None
    #: ``format=web`` with ``signing_key``: the clip it was trained from (its SHA-256 is recorded).
    source_clip: Optional[str] = None
    #: random samples on which ONNX Runtime is checked against PyTorch.
    verify_samples: int = 65536
    #: largest accepted difference (rgb absolute, sigma relative to max(1, |sigma|)).
    tolerance: float = 1e-3

    def __post_init__(self) -> None:
        signed = self.format == "web" and bool(self.owner) and bool(self.source_clip)
        check_ranges("export", self, format=one_of(EXPORT_FORMATS), verify_samples=at_least(1),
                     tolerance=above(0),
                     signing_key=Rule(lambda v: not v or signed,
                                      "null unless export.format=web, export.owner=<name> and "
                                      "export.source_clip=<the clip it was trained from> are "
                                      "given (it signs a web package)"))


#: what ``task=export`` writes: the radiance function as ONNX, or a baked avatar's web package
EXPORT_FORMATS = ("onnx", "web")


@dataclass
class BakeConfig:
    """The bake task's options (``bake.*``): a trained checkpoint -> a baked one."""

    #: file to write; null: ``<run dir>/baked.pt``.
    output: Optional[str] = None
    #: the field the bake writes: a registered field whose ``create_from`` hook fills it
    #: from the trained one (``baked``: the sparse grid the fused marcher and the page read).
    field: str = "baked"
    #: bake cells along each side of the scene box.
    resolution: int = 128
    #: rings of cells added around the occupied ones (the warp moves the head a little).
    dilation: int = 1
    #: keep only cells where the trained density's optical thickness per marching step reaches
    #: this somewhere (plus a ring around them); 0: keep every occupied cell.
    min_thickness: float = 1e-3
    #: the distillation: the ``Trainer``'s options (every ``train.*`` key, checked by
    #: TrainConfig) with the bake's own defaults, e.g. ``bake.distil.steps=0`` (none). Only
    #: the baked tables and the colour head train. Sharpening: ``weight_entropy`` 1e-2 by
    #: measurement (docs/performance.md "Sharp density"): the main job's bake went from 17.6
    #: to 7.9 samples per pixel with pruning, at +0.1 dB held out; ``distortion`` 1e-2 and
    #: entropy 1e-3 sharpened less. ``frames_per_batch`` 4: the deformer's node network runs
    #: once per distinct code. ``occupancy_codes``: the training codes (farthest-point bank)
    #: whose warps decide the bake cells, as training's occupancy grid took them; ``kernels``:
    #: the compositor of the distillation and of the visibility pass.
    distil: TrainConfig = default(default_factory=lambda: TrainConfig(
        steps=200, max_seconds=0.0, batch_rays=2048, lr_decay_steps=0, frames_per_batch=4,
        lr_final_ratio=1.0, weight_entropy=1e-2))
    #: after distillation, empty every occupancy cell whose samples weigh less than
    #: ``prune_weight`` in every pixel of ``prune_frames`` training frames from their own
    #: cameras (framework/training/bake.py ``seen_cells``) and less than
    #: ``prune_seat_weight`` in every pixel of each seat of ``render.*``'s table at the codes
    #: of ``prune_seat_frames`` training frames, ``prune_seat_size`` pixels square
    #: (``seat_cells``: what the other participants see, at the largest size a seat is drawn;
    #: 0 frames: the webcam's views only); 0: keep all. Haze and unseen floaters that rays
    #: would still step through go; the baked vertices no remaining cell reaches are then
    #: dropped from the tables. The seats' threshold by measurement (docs/performance.md
    #: "Holes at the seats", single_face.mp4): at 0.01 the seats keep their haze too (7.2
    #: samples per pixel), at 0.02 the face stays as whole as the unpruned bake's.
    prune_weight: float = 0.01
    #: training frames whose own views decide which cells ``prune_weight`` keeps.
    prune_frames: int = 32
    #: the seats' threshold (see ``prune_weight``).
    prune_seat_weight: float = 0.02
    #: training frames whose codes the seats are rendered at for pruning (0: no seats).
    prune_seat_frames: int = 8
    #: side of the seat views pruning renders, pixels (the largest a seat is drawn).
    prune_seat_size: int = 224
    #: the baked avatar's early-termination transmittance (``sampler.early_stop_eps``; null:
    #: the trained avatar's, 1e-4): a ray stops once this little light is left behind it.
    #: 3e-2 by measurement (docs/performance.md "Holes at the seats"): with the seats'
    #: cells kept, single_face.mp4's bake marches 5.8 samples per pixel at 3e-2 against 7.2
    #: at 1e-2, for -0.07 dB held out (1e-2 had taken the synthetic head from 7.9 to 5.3).
    early_stop_eps: Optional[float] = 3e-2

    def __post_init__(self) -> None:
        check_ranges("bake", self, resolution=within(2, 1024), dilation=at_least(0),
                     min_thickness=at_least(0), prune_weight=within(0, 1),
                     prune_frames=at_least(0), prune_seat_frames=at_least(0),
                     prune_seat_weight=within(0, 1),
                     prune_seat_size=at_least(1),
                     early_stop_eps=optional(within(0, 1)))


@dataclass
class RoundtableConfig:
    """The whole job: the run-wide keys, one slot per component kind, one section per stage."""

    #: seeds every RNG of the job (torch, numpy, the samplers): a fixed step count reproduces.
    seed: int = 0
    #: ``cpu``, ``cuda``, ``cuda:1``... ; ``auto`` takes CUDA when present.
    device: str = "auto"
    #: metric keys a job returns to a sweeper (Optuna), e.g. ``[psnr_val, ms_per_frame]``.
    objectives: List[str] = default(default_factory=list)
    task: Any = None
    data: Any = None
    encoder: Any = None
    deformer: Any = None
    sampler: Any = None
    field: Any = None
    pose: Any = None
    refiner: Any = None
    train: TrainConfig = default(default_factory=TrainConfig)
    evaluate: EvaluateConfig = default(default_factory=EvaluateConfig)
    render: RenderConfig = default(default_factory=RenderConfig)
    stream: StreamConfig = default(default_factory=StreamConfig)
    view: ViewConfig = default(default_factory=ViewConfig)
    serve: ServeConfig = default(default_factory=ServeConfig)
    join: JoinConfig = default(default_factory=JoinConfig)
    export: ExportConfig = default(default_factory=ExportConfig)
    bake: BakeConfig = default(default_factory=BakeConfig)
    inference: InferenceConfig = default(default_factory=InferenceConfig)
    bench: BenchConfig = default(default_factory=BenchConfig)
    #: ``task=report``: the multirun directory whose jobs are collected.
    sweep_dir: Optional[str] = None
    #: the avatar file (a trained ``checkpoint.pt`` or a bake) of every task that loads one:
    #: evaluate, render, bench, stream, serve, view, export, bake and analyze -- one key, so a
    #: command moves from one task to the next by changing ``task=`` only. ``task=bench``
    #: without it times an untrained graph built from the config; ``train.checkpoint`` is
    #: where training writes (and resumes from), not this.
    avatar: Optional[str] = None


def register_schema() -> None:
    """Store the top-level schema as ``roundtable_schema`` (first in ``config.yaml``'s defaults)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="roundtable_schema", node=RoundtableConfig)


def inference_options(cfg: DictConfig) -> InferenceConfig:
    """The ``inference.*`` section as its dataclass (checked); defaults where a config (e.g. a
    checkpoint's model config) has none."""
    from omegaconf import OmegaConf

    node = cfg.get("inference") if cfg is not None else None
    return InferenceConfig() if node is None else OmegaConf.to_object(node)


def check_seed(seed: Any) -> None:
    """A seed every RNG takes (torch's are 64-bit, numpy's non-negative): beyond them the job
    would fail at its first use of the seed with an OverflowError."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2 ** 63:
        raise ConfigError(f"seed={seed}: must be an integer in [0, 2^63)")


def device_of(cfg: DictConfig) -> str:
    """The configured device, checked: a name torch knows, and present on this machine."""
    import torch

    if cfg.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    name = str(cfg.device)
    try:
        device = torch.device(name)
    except (RuntimeError, ValueError):
        raise ConfigError(f"device={name} is not a device; use auto, cpu, cuda or cuda:<index>"
                          ) from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(f"device={name}: this machine has no CUDA device (torch "
                              f"{torch.__version__}); use device=cpu or device=auto")
        if device.index is not None and device.index >= count:
            raise ConfigError(f"device={name}: this machine has {count} CUDA device(s) "
                              f"(cuda:0..cuda:{count - 1})")
    elif device.type != "cpu":
        raise ConfigError(f"device={name}: Roundtable runs on cpu or cuda")
    return name
