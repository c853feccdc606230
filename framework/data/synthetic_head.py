"""A procedural talking head: a vertex-coloured mesh whose expression parameters deform it.

Built from our own code (no scans, no downloads) so that every quantity the capture pipeline
estimates has an exact ground truth. The head frame is the one of ``docs/capture.md`` (metres,
x to the viewer's right, y down, z into the face; origin at the head centre, at eye height).

- **Skin** is one latitude-longitude grid over a deformed ellipsoid, denser over the face, with
  a nose, eye sockets, brow ridge, lips, chin and cheeks sculpted as displacements, and a hair
  cap pushed outward above a hairline. The grid has the mouth line twice (an upper-lip row and a
  lower-lip row at the same place) with the faces between them removed inside the mouth: a slit
  that opens when the jaw turns, showing a dark mouth cavity with teeth behind it.
- **Eyes** are spheres (white, iris, pupil) sitting in the sockets; the skin over each eye wraps
  a slightly larger sphere (the lids), and the almond-shaped eye opening is cut out of it. A
  blink lowers the upper edge of the opening until it is closed.
- **Expressions** ``jaw, smile, blink, brow`` in [0, 1]: the jaw turns the lower face about an
  axis near the ears, a smile lifts and widens the mouth corners and raises the cheeks, a brow
  raise lifts the brows. Deformations have compact support, so the *stable* landmarks (forehead,
  nose, temples, ears, cheekbones) stay exactly fixed.
- **Shading**: Lambert with a light fixed in the head frame, baked into the vertex colours. A
  light that moved with the head would make appearance depend on pose, which a head-centred NeRF
  cannot represent and which would make the ground-truth novel views inconsistent.
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np

from framework.data.landmark_set import LandmarkSet
from framework.data.raycast import ColouredMesh, vertex_normals
from framework.core.errors import InputError

EXPRESSIONS = ("jaw", "smile", "blink", "brow")

# Proportions, metres (head frame).
HALF_WIDTH, TOP, BOTTOM, DEPTH = 0.075, 0.115, 0.13, 0.095
HAIR_THICKNESS = 0.008
EYE_X, EYE_Y = 0.031, 0.0  # eye centres at (+-EYE_X, EYE_Y)
EYE_RADIUS = 0.0135  # the eyeball
LID_RADIUS = 0.0152  # the skin wrapped over it
EYE_PROTRUSION = 0.0065  # of the eyeball's front beyond the socket surface
EYE_HALF_WIDTH, UPPER_LID, LOWER_LID = 0.0115, 0.0055, 0.0038
BROW_X, BROW_Y = 0.03, -0.021
MOUTH_Y, MOUTH_HALF_WIDTH = 0.072, 0.024
JAW_PIVOT = np.array([0.0, 0.01, 0.0])
JAW_MAX_ANGLE = 0.25  # radians at jaw = 1
LIGHT = np.array([-0.35, -0.55, -1.0]) / np.linalg.norm([-0.35, -0.55, -1.0])
AMBIENT, DIFFUSE = 0.32, 0.68

SKIN = np.array([0.86, 0.66, 0.54])
LIPS = np.array([0.72, 0.34, 0.34])
BROWS = np.array([0.22, 0.15, 0.11])
HAIR = np.array([0.24, 0.16, 0.11])
SCLERA = np.array([0.93, 0.92, 0.88])
IRIS = np.array([0.30, 0.42, 0.55])
PUPIL = np.array([0.04, 0.04, 0.05])
MOUTH_INSIDE = np.array([0.20, 0.05, 0.06])
TEETH = np.array([0.86, 0.84, 0.76])
SHIRT = np.array([0.20, 0.30, 0.55])

N_AZIMUTH, N_ELEVATION = 192, 184


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _bump(dx: np.ndarray, dy: np.ndarray, rx: float, ry: float) -> np.ndarray:
    """Compactly supported bump: 1 at the centre, exactly 0 outside the ellipse (rx, ry)."""
    q = (dx / rx) ** 2 + (dy / ry) ** 2
    return np.where(q < 1.0, (1.0 - q) ** 2, 0.0)


def _front(z: np.ndarray) -> np.ndarray:
    """1 on the face (z < -0.05), 0 from the sides backwards: keeps facial bumps off the back."""
    return _smoothstep(0.03, 0.05, -z)


def _warp(u: np.ndarray, c: float) -> np.ndarray:
    """Monotone map of [-1, 1] onto itself, ``1 / (1 - c)`` times denser around 0."""
    return u - c * np.sin(np.pi * u) / np.pi


def _elevations() -> Tuple[np.ndarray, int]:
    """Grid rows (elevation, bottom to top), denser over the face, with the mouth line twice.

    Returns the rows and the index of the upper-lip row (the lower-lip row is the one before).
    """
    fine = np.linspace(-np.pi / 2 + 0.03, np.pi / 2 - 0.03, 4000)
    top = 1.0 - _smoothstep(0.35, 0.5, fine)
    density = 1.0 + (2.5 * _smoothstep(-1.2, -1.05, fine)
                     + 3.5 * _smoothstep(-0.8, -0.68, fine)) * top  # chin, then eyes to mouth
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * np.diff(fine))])
    rows = np.interp(np.linspace(0.0, cdf[-1], N_ELEVATION - 1), cdf, fine)
    mouth_b = -np.arcsin(MOUTH_Y / BOTTOM)
    k = int(np.argmin(np.abs(rows - mouth_b)))
    rows[k] = mouth_b
    return np.insert(rows, k + 1, mouth_b), k + 1


def _base_surface(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The ellipsoid the skin starts from: narrower towards the chin."""
    s, c = np.sin(b), np.cos(b)
    low = np.clip(-s, 0.0, 1.0)
    rx = HALF_WIDTH * (1.0 - 0.25 * low ** 2)
    rz = DEPTH * (1.0 - 0.08 * low ** 2)
    ry = np.where(s < 0, BOTTOM, TOP)
    return np.stack([rx * c * np.sin(a), -ry * s, -rz * c * np.cos(a)], axis=-1)


def _face_relief(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Depth offset (negative: towards the viewer) of nose, sockets, brows, lips, chin, cheeks."""
    ax = np.abs(x)
    t = np.clip((y + 0.004) / 0.049, 0.0, 1.0)
    nose = np.select([y < -0.015, y < -0.004, y <= 0.045, y < 0.058],
                     [0.0, 0.005 * ((y + 0.015) / 0.011) ** 2, 0.005 + 0.019 * t ** 1.5,
                      0.024 * (1.0 - ((y - 0.045) / 0.013) ** 2)], 0.0)
    sigma = 0.007 + 0.008 * t
    nose = nose * np.exp(-0.5 * (x / sigma) ** 2)
    return (-nose
            + 0.003 * _bump(ax - EYE_X, y - EYE_Y, 0.022, 0.016)
            - 0.004 * _bump(ax - BROW_X, y - BROW_Y, 0.03, 0.012)
            - 0.005 * _bump(x, y - MOUTH_Y, 0.03, 0.013)
            - 0.007 * _bump(x, y - 0.105, 0.025, 0.02)
            - 0.004 * _bump(ax - 0.04, y - 0.03, 0.025, 0.03))


def _hair_weight(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """0 below the hairline, 1 a little above it: high on the forehead, low at the nape."""
    c = np.cos(a)
    hairline = np.where(c >= 0, 0.15 + 0.47 * c ** 2, 0.15 - 0.65 * c ** 2)
    return _smoothstep(0.0, 0.08, b - hairline)


def _texture_noise(points: np.ndarray, rng: np.random.Generator, n: int = 8) -> np.ndarray:
    """Smooth value in about [-1, 1]: a sum of random plane waves (skin blotches, hair streaks)."""
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    freq = rng.uniform(30.0, 110.0, size=n)
    phase = rng.uniform(0.0, 2 * np.pi, size=n)
    return np.sin(points @ (dirs * freq[:, None]).T + phase).sum(1) / np.sqrt(n / 2)


def _ellipsoid(centre: Sequence[float], radii: Sequence[float], subdivisions: int
               ) -> Tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return (np.asarray(sphere.vertices) * np.asarray(radii) + np.asarray(centre),
            np.asarray(sphere.faces))


def _tube(radius: float, top: float, bottom: float, z: float, rings: int = 24,
          sections: int = 72) -> Tuple[np.ndarray, np.ndarray]:
    """A vertical open-topped cylinder (the neck; its top is hidden inside the head), closed at
    the bottom, with rings along its length so vertex colours can change along it."""
    ang = np.linspace(0.0, 2 * np.pi, sections, endpoint=False)
    ys = np.linspace(top, bottom, rings)
    ring = np.stack([radius * np.sin(ang), np.zeros_like(ang), -radius * np.cos(ang)], -1)
    v = (ring[None] + np.stack([np.zeros_like(ys), ys, np.full_like(ys, z)], -1)[:, None])
    v = np.concatenate([v.reshape(-1, 3), [[0.0, bottom, z]]])
    idx = np.arange(rings * sections).reshape(rings, sections)
    i00, i01 = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
    i10, i11 = idx[1:], np.roll(idx, -1, axis=1)[1:]
    last, centre = idx[-1], len(v) - 1
    faces = np.concatenate([np.stack([i00, i11, i01], -1).reshape(-1, 3),
                            np.stack([i00, i10, i11], -1).reshape(-1, 3),
                            np.stack([last, np.full_like(last, centre), np.roll(last, -1)], -1)])
    return v, faces


class SyntheticHead:
    """The head of one synthetic subject; ``seed`` varies its skin and hair texture."""

    def __init__(self, seed: int = 0):
        rng = np.random.default_rng(seed)
        self._build_skin(rng)
        self._build_parts()
        self._build_landmarks()
        self._split_static()

    # ------------------------------------------------------------------ construction
    def _build_skin(self, rng: np.random.Generator) -> None:
        rows, upper_row = _elevations()
        cols = np.pi * _warp(np.linspace(-1.0, 1.0, N_AZIMUTH, endpoint=False), 0.75)
        b, a = np.meshgrid(rows, cols, indexing="ij")  # [rows, cols]
        base = _base_surface(a, b)
        x, y = base[..., 0], base[..., 1]
        pts = base.copy()
        pts[..., 2] += _face_relief(x, y) * _front(base[..., 2])
        normal = base / np.array([HALF_WIDTH, TOP, DEPTH]) ** 2
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        hair = _hair_weight(a, b)
        pts += HAIR_THICKNESS * hair[..., None] * normal

        # the eyeballs sit in the sockets; the skin over them wraps a sphere slightly larger
        self.eye_centres = []
        for side in (-1.0, 1.0):
            j = np.argmin(np.abs(cols - np.arcsin(side * EYE_X / HALF_WIDTH)))
            i = np.argmin(np.abs(rows - 0.0))
            centre = np.array([side * EYE_X, EYE_Y, pts[i, j, 2] - EYE_PROTRUSION + EYE_RADIUS])
            self.eye_centres.append(centre)
            off = pts - centre
            dist = np.linalg.norm(off, axis=-1, keepdims=True)
            inside = dist < LID_RADIUS
            pts = np.where(inside, centre + off / np.maximum(dist, 1e-12) * LID_RADIUS, pts)
        self.eye_centres = np.array(self.eye_centres)

        n_r, n_c = b.shape
        idx = np.arange(n_r * n_c).reshape(n_r, n_c)
        i00, i01 = idx[:-1], np.roll(idx, -1, axis=1)[:-1]
        i10, i11 = idx[1:], np.roll(idx, -1, axis=1)[1:]
        faces = np.concatenate([np.stack([i00, i01, i11], -1).reshape(-1, 3),
                                np.stack([i00, i11, i10], -1).reshape(-1, 3)])
        self.skin_vertices = pts.reshape(-1, 3)
        # rows below the upper-lip row (the lower-lip row included) turn with the jaw
        self.skin_lower = (np.arange(n_r) < upper_row)[:, None].repeat(n_c, 1).reshape(-1)
        centroid = self.skin_vertices[faces].mean(1)
        lower_face = self.skin_lower[faces]
        slit = (lower_face.any(1) & ~lower_face.all(1) & (np.abs(centroid[:, 0]) < MOUTH_HALF_WIDTH)
                & (centroid[:, 2] < 0))
        self.skin_faces = faces[~slit]
        self._skin_centroids = self.skin_vertices[self.skin_faces].mean(1)
        on_lid = np.zeros(len(self.skin_vertices), bool)
        for centre in self.eye_centres:
            on_lid |= np.abs(np.linalg.norm(self.skin_vertices - centre, axis=1)
                             - LID_RADIUS) < 1e-9
        self._vertex_on_lid = on_lid
        self._face_on_lid = on_lid[self.skin_faces].all(1)
        self.skin_colours = self._skin_albedo(rng, hair.reshape(-1), on_lid)

    def _skin_albedo(self, rng: np.random.Generator, hair: np.ndarray,
                     on_lid: np.ndarray) -> np.ndarray:
        p = self.skin_vertices
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        ax, front = np.abs(x), _front(z)
        skin = SKIN * (1.0 + 0.05 * _texture_noise(p, rng))[:, None]
        blush = 0.5 * _bump(ax - 0.042, y - 0.04, 0.025, 0.02) * front
        skin = skin * (1 - blush[:, None]) + np.array([0.86, 0.55, 0.50]) * blush[:, None]
        skin = np.where(on_lid[:, None], skin * np.array([0.93, 0.88, 0.87]), skin)
        lip_h = np.where(y < MOUTH_Y, 0.0065, 0.0095)
        lips = (1.0 - _smoothstep(0.75, 1.0, (x / (MOUTH_HALF_WIDTH + 0.003)) ** 2
                                  + ((y - MOUTH_Y) / lip_h) ** 2)) * front
        colour = skin * (1 - lips[:, None]) + LIPS * lips[:, None]
        dx = ax - BROW_X
        arch = BROW_Y - 0.004 * np.clip(1.0 - (dx / 0.02) ** 2, 0.0, 1.0)
        thick = 0.0032 * np.clip(1.0 - 0.5 * (dx + 0.02) / 0.04, 0.3, 1.0)
        brows = ((1.0 - _smoothstep(0.6, 1.0, np.abs(y - arch) / thick))
                 * (1.0 - _smoothstep(0.018, 0.022, np.abs(dx))) * front)
        colour = colour * (1 - brows[:, None]) + BROWS * brows[:, None]
        streaks = HAIR * (1.0 + 0.18 * _texture_noise(p * np.array([3.0, 0.4, 3.0]), rng))[:, None]
        return colour * (1 - hair[:, None]) + streaks * hair[:, None]

    def _build_parts(self) -> None:
        """Static parts: eyeballs, ears, neck, mouth cavity (vertices, faces, albedo)."""
        parts: List[Tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        for centre in self.eye_centres:
            v, f = _ellipsoid(centre, [EYE_RADIUS] * 3, 4)
            off = (v - centre) / EYE_RADIUS
            angle = np.arccos(np.clip(-off[:, 2], -1.0, 1.0))  # from the gaze (-z)
            iris = _smoothstep(0.47, 0.43, angle)
            pupil = _smoothstep(0.21, 0.18, angle)
            col = SCLERA * (1 - iris[:, None]) + IRIS * iris[:, None]
            parts.append((v, f, col * (1 - pupil[:, None]) + PUPIL * pupil[:, None]))
        self.ear_parts = []
        for side in (-1.0, 1.0):
            v, f = _ellipsoid([side * 0.077, 0.012, 0.008], [0.011, 0.029, 0.018], 3)
            self.ear_parts.append(len(parts))
            parts.append((v, f, np.tile(SKIN * np.array([0.97, 0.9, 0.88]), (len(v), 1))))
        v, f = _tube(radius=0.052, top=0.07, bottom=0.22, z=0.012)
        shirt = _smoothstep(0.185, 0.19, v[:, 1])[:, None]
        parts.append((v, f, SKIN * (1 - shirt) + SHIRT * shirt))
        mouth = np.array([0.0, MOUTH_Y + 0.002, -0.035])
        v, f = _ellipsoid(mouth, [0.026, 0.016, 0.03], 3)
        teeth = ((v[:, 1] < mouth[1] - 0.003) & (v[:, 2] < mouth[2] - 0.022)).astype(float)
        parts.append((v, f, MOUTH_INSIDE * (1 - teeth[:, None]) + TEETH * teeth[:, None]))

        offset = 0
        self._part_ranges, verts, faces, cols = [], [], [], []
        for v, f, c in parts:
            self._part_ranges.append((offset, offset + len(v)))
            verts.append(v)
            faces.append(f + len(self.skin_vertices) + offset)
            cols.append(c)
            offset += len(v)
        self.part_vertices = np.concatenate(verts)
        self.part_faces = np.concatenate(faces)
        self.part_colours = np.concatenate(cols)

    # ------------------------------------------------------------------ landmarks
    def _build_landmarks(self) -> None:
        names: List[str] = []
        groups = {g: [] for g in ("stable", "eyes", "brows", "mouth", "jaw", "nose", "ears",
                                  "cheeks", "forehead")}
        self._surface_idx: List[Tuple[int, int]] = []  # (landmark, skin vertex)
        self._ear_idx: List[Tuple[int, int]] = []  # (landmark, part vertex)
        self._lid_specs: List[Tuple[int, int, float, str]] = []  # (landmark, eye, q, edge)
        skin, lower = self.skin_vertices, self.skin_lower
        front = skin[:, 2] < -0.03

        def add(name: str, *group_names: str) -> int:
            names.append(name)
            for g in group_names:
                groups[g].append(len(names) - 1)
            return len(names) - 1

        def surface(name: str, x: float, y: float, *g: str, below: bool = False) -> None:
            ok = front & (lower == below) if abs(y - MOUTH_Y) < 1e-9 else front
            d = np.where(ok, (skin[:, 0] - x) ** 2 + (skin[:, 1] - y) ** 2, np.inf)
            self._surface_idx.append((add(name, *g), int(np.argmin(d))))

        sides = (("right", -1.0), ("left", 1.0))  # the subject's right is the viewer's left
        surface("forehead_centre", 0.0, -0.056, "stable", "forehead")
        for s, sx in sides:
            surface(f"forehead_{s}", sx * 0.03, -0.05, "stable", "forehead")
        for name, y in (("nose_bridge_top", -0.004), ("nose_bridge_mid", 0.016),
                        ("nose_tip", 0.045), ("nose_base", 0.057)):
            surface(name, 0.0, y, "stable", "nose")
        for s, sx in sides:
            surface(f"nostril_{s}", sx * 0.012, 0.051, "stable", "nose")
            surface(f"temple_{s}", sx * 0.062, -0.02, "stable")
            surface(f"cheekbone_{s}", sx * 0.052, 0.012, "stable")
        for k, (s, sx) in enumerate(sides):
            start, stop = self._part_ranges[self.ear_parts[k]]
            v = self.part_vertices[start:stop]
            for what, i in (("top", np.argmin(v[:, 1])), ("lobe", np.argmax(v[:, 1])),
                            ("front", np.argmin(v[:, 2]))):
                self._ear_idx.append((add(f"ear_{what}_{s}", "stable", "ears"), start + int(i)))
        for s, sx in sides:
            for what, dx in (("inner", 0.012), ("mid", 0.03), ("outer", 0.046)):
                surface(f"brow_{what}_{s}", sx * dx, BROW_Y - 0.003 * (what == "mid"), "brows")
        for k, (s, sx) in enumerate(sides):
            c = self.eye_centres[k]
            for name, q in (("corner_inner", -sx), ("corner_outer", sx)):
                # corners do not move with a blink: the lid vertex nearest the opening's end
                d = np.where(self._vertex_on_lid & (skin[:, 2] < c[2]),
                             (skin[:, 0] - c[0] - q * EYE_HALF_WIDTH) ** 2
                             + (skin[:, 1] - c[1]) ** 2, np.inf)
                self._surface_idx.append((add(f"eye_{name}_{s}", "eyes"), int(np.argmin(d))))
            for name, q, edge in (("upper_inner", -0.45 * sx, "upper"),
                                  ("upper_mid", 0.0, "upper"),
                                  ("upper_outer", 0.45 * sx, "upper"), ("lower_mid", 0.0, "lower")):
                self._lid_specs.append((add(f"eye_{name}_{s}", "eyes"), k, q, edge))
        for s, sx in sides:
            surface(f"mouth_corner_{s}", sx * MOUTH_HALF_WIDTH, MOUTH_Y, "mouth")
        surface("upper_lip_top", 0.0, MOUTH_Y - 0.0065, "mouth")
        surface("upper_lip_mid", 0.0, MOUTH_Y, "mouth")
        surface("lower_lip_mid", 0.0, MOUTH_Y, "mouth", below=True)
        surface("lower_lip_bottom", 0.0, MOUTH_Y + 0.0095, "mouth")
        for s, sx in sides:
            surface(f"upper_lip_{s}", sx * 0.012, MOUTH_Y, "mouth")
            surface(f"lower_lip_{s}", sx * 0.012, MOUTH_Y, "mouth", below=True)
        surface("chin", 0.0, 0.112, "jaw")
        for s, sx in sides:
            surface(f"chin_{s}", sx * 0.02, 0.107, "jaw")
            surface(f"jaw_{s}", sx * 0.042, 0.088, "jaw")
            surface(f"jaw_angle_{s}", sx * 0.055, 0.062, "jaw")
        for s, sx in sides:
            surface(f"cheek_{s}", sx * 0.035, 0.045, "cheeks")
        self.landmark_set = LandmarkSet("synthetic-head", tuple(names),
                                        {g: tuple(v) for g, v in groups.items()})

    def _lid_point(self, eye: int, q: float, edge: str, blink: float) -> np.ndarray:
        c = self.eye_centres[eye]
        dx = q * EYE_HALF_WIDTH
        shape = 1.0 - q * q
        upper = UPPER_LID - blink * (UPPER_LID + LOWER_LID)
        dy = -upper * shape if edge == "upper" else LOWER_LID * shape
        dz = -np.sqrt(LID_RADIUS ** 2 - dx * dx - dy * dy)
        return c + np.array([dx, dy, dz])

    # ------------------------------------------------------------------ expression
    @staticmethod
    def check_expression(expression: Sequence[float]) -> np.ndarray:
        e = np.asarray(expression, dtype=np.float64).reshape(-1)
        if e.shape != (len(EXPRESSIONS),) or not np.isfinite(e).all() or (e < 0).any() \
                or (e > 1).any():
            raise InputError(f"synthetic head expression: expected {len(EXPRESSIONS)} values "
                             f"({', '.join(EXPRESSIONS)}) in [0, 1], got {np.asarray(expression)}")
        return e

    @staticmethod
    def deform(points: np.ndarray, below_mouth: np.ndarray, expression: np.ndarray) -> np.ndarray:
        """Move canonical points by the expression; ``below_mouth`` marks points on the jaw."""
        jaw, smile, _, brow = expression
        x, y, z = points[:, 0], points[:, 1], points[:, 2]
        ax, side, front = np.abs(x), np.sign(x), _front(z)
        out = points.copy()
        wb = _bump(ax - BROW_X, y - BROW_Y, 0.03, 0.018) * front
        out[:, 1] -= 0.008 * brow * wb
        ws = _bump(ax - MOUTH_HALF_WIDTH, y - MOUTH_Y, 0.02, 0.02) * front
        out[:, 0] += 0.005 * smile * ws * side
        out[:, 1] -= 0.006 * smile * ws
        out[:, 2] += 0.003 * smile * ws
        wc = _bump(ax - 0.035, y - 0.045, 0.02, 0.02) * front
        out[:, 1] -= 0.003 * smile * wc
        out[:, 2] -= 0.002 * smile * wc
        t = _smoothstep(0.0, 0.025, y - MOUTH_Y)
        lens = 1.0 - _smoothstep(0.55 * MOUTH_HALF_WIDTH, MOUTH_HALF_WIDTH, ax)
        wide = 1.0 - _smoothstep(0.03, 0.065, ax)
        angle = JAW_MAX_ANGLE * jaw * below_mouth * ((1 - t) * lens + t * wide) * front
        rel = out - JAW_PIVOT
        cos, sin = np.cos(angle), np.sin(angle)
        out[:, 1] = JAW_PIVOT[1] + rel[:, 1] * cos - rel[:, 2] * sin
        out[:, 2] = JAW_PIVOT[2] + rel[:, 1] * sin + rel[:, 2] * cos
        return out

    def _open_eye_faces(self, blink: float) -> np.ndarray:
        """Dynamic faces inside either eye opening (removed, so the eyeball shows through)."""
        inside = np.zeros(len(self._dynamic_faces), bool)
        upper = UPPER_LID - blink * (UPPER_LID + LOWER_LID)
        for c in self.eye_centres:
            d = self._dynamic_centroids - c
            q = d[:, 0] / EYE_HALF_WIDTH
            shape = 1.0 - q * q
            inside |= (self._dynamic_on_lid & (np.abs(q) < 1.0) & (d[:, 1] > -upper * shape)
                       & (d[:, 1] < LOWER_LID * shape) & (d[:, 2] < 0))
        return inside

    def _split_static(self) -> None:
        """Order the faces static-first: a face is dynamic when an expression can move one of
        its vertices or a blink can cut it out of an eye opening."""
        moved = np.linalg.norm(self.deform(self.skin_vertices, self.skin_lower,
                                           np.array([1.0, 1.0, 0.0, 1.0]))
                               - self.skin_vertices, axis=1) > 0
        dynamic = moved[self.skin_faces].any(1) | self._face_on_lid
        self._static_faces = np.concatenate([self.skin_faces[~dynamic], self.part_faces])
        self._dynamic_faces = self.skin_faces[dynamic]
        self._dynamic_centroids = self._skin_centroids[dynamic]
        self._dynamic_on_lid = self._face_on_lid[dynamic]
        self._albedo = np.concatenate([self.skin_colours, self.part_colours])

    def mesh(self, expression: Sequence[float]) -> ColouredMesh:
        """The shaded, deformed head for one expression ``(jaw, smile, blink, brow)``."""
        e = self.check_expression(expression)
        vertices = np.concatenate([self.deform(self.skin_vertices, self.skin_lower, e),
                                   self.part_vertices])
        dynamic = self._dynamic_faces[~self._open_eye_faces(e[2])]
        faces = np.concatenate([self._static_faces, dynamic])
        normals = vertex_normals(vertices, faces)
        shade = AMBIENT + DIFFUSE * np.clip(normals @ LIGHT, 0.0, None)
        return ColouredMesh(vertices, faces, np.clip(self._albedo * shade[:, None], 0.0, 1.0),
                            static_faces=len(self._static_faces), static_key=self)

    def landmarks(self, expression: Sequence[float]) -> np.ndarray:
        """``[L, 3]`` head-frame landmark positions for one expression."""
        e = self.check_expression(expression)
        out = np.empty((self.landmark_set.count, 3))
        lm, vi = np.array(self._surface_idx).T
        out[lm] = self.deform(self.skin_vertices[vi], self.skin_lower[vi], e)
        for lm_i, pi in self._ear_idx:
            out[lm_i] = self.part_vertices[pi]
        lids = np.array([self._lid_point(k, q, edge, e[2]) for _, k, q, edge in self._lid_specs])
        out[[s[0] for s in self._lid_specs]] = self.deform(lids, np.zeros(len(lids), bool), e)
        return out

    def scene_aabb(self, margin: float = 0.01) -> np.ndarray:
        """A head-frame box around head, hair, ears and neck for every expression."""
        pts = np.concatenate([self.skin_vertices, self.part_vertices,
                              self.deform(self.skin_vertices, self.skin_lower,
                                          np.array([1.0, 1.0, 0.0, 1.0]))])
        return np.concatenate([pts.min(0) - margin, pts.max(0) + margin])
