"""The preprocess contact sheet: sample crops (mask tint, landmarks) and the virtual cameras.

One PNG to check a dataset at a glance: are the crops centred, do masks cover head, hair and
neck, do landmarks sit on the face, and do the head-centred cameras form the smooth arc around
the head that the thesis' Figure 4.3 shows (a jittering or flipped camera is visible at once).
Excluded frames (``framework/data/quality.py``) get a red border and their reason, and up to half
the tiles go to them, so a user sees what was left out and can judge whether rightly.
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence

import numpy as np

from framework.core.io import atomic_path


def _frustum_lines(camera_to_head: np.ndarray, K: np.ndarray, size: Sequence[int],
                   depth: float) -> np.ndarray:
    """Line segments ``[8, 2, 3]`` of a camera's frustum (apex to 4 corners, image rectangle)."""
    h, w = size
    corners = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], np.float64)
    rays = corners @ np.linalg.inv(K).T * depth
    pts = rays @ camera_to_head[:3, :3].T + camera_to_head[:3, 3]
    apex = camera_to_head[:3, 3]
    return np.array([[apex, p] for p in pts] + [[pts[i], pts[(i + 1) % 4]] for i in range(4)])


def _spread(indices: Sequence[int], k: int) -> List[int]:
    """At most ``k`` of ``indices``, evenly spread."""
    if not len(indices) or k <= 0:
        return []
    at = np.unique(np.linspace(0, len(indices) - 1, min(k, len(indices))).round().astype(int))
    return [int(indices[i]) for i in at]


def write_contact_sheet(path: "str | Path", images: Sequence[np.ndarray],
                        masks: Sequence[np.ndarray], landmarks: Sequence[np.ndarray],
                        labels: Sequence[str], cameras: np.ndarray, intrinsics: np.ndarray,
                        image_size: Sequence[int], scene_aabb: Sequence[float],
                        head_points: Optional[np.ndarray] = None, title: str = "",
                        max_tiles: int = 12,
                        excluded: Optional[Sequence[Optional[str]]] = None) -> None:
    """Write the contact sheet PNG atomically.

    ``images/masks/landmarks/labels``: the dataset frames (a spread of at most ``max_tiles`` is
    shown); ``excluded``: per frame, why it is excluded, or None; ``cameras [F, 4, 4]``
    camera-to-head and ``intrinsics [F, 3, 3]`` of every frame; ``head_points [L, 3]`` (the face
    model) are drawn in the head frame with the scene box.
    """
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    n = len(images)
    reasons = list(excluded) if excluded is not None else [None] * n
    flagged = _spread([i for i in range(n) if reasons[i]], max_tiles // 2)
    kept = _spread([i for i in range(n) if not reasons[i]], max_tiles - len(flagged))
    pick = sorted(flagged + kept)
    cols = min(6, len(pick))
    rows = -(-len(pick) // cols)
    fig = plt.figure(figsize=(2.2 * cols, 2.3 * rows + 5.0), dpi=90)
    grid = fig.add_gridspec(rows + 1, cols, height_ratios=[1.0] * rows + [2.2])
    for k, i in enumerate(pick):
        ax = fig.add_subplot(grid[k // cols, k % cols])
        img = np.asarray(images[i], np.float32) / 255.0
        fg = (np.asarray(masks[i]) > 127)[..., None]
        tinted = np.where(fg, img, 0.35 * img + 0.65 * np.array([0.1, 0.2, 0.6]))
        ax.imshow(tinted, extent=(0, img.shape[1], img.shape[0], 0))
        lm = np.asarray(landmarks[i])
        ax.scatter(lm[:, 0], lm[:, 1], s=0.6, c="lime", linewidths=0)
        if reasons[i]:
            ax.add_patch(Rectangle((0, 0), img.shape[1], img.shape[0], fill=False,
                                   edgecolor="red", linewidth=4, clip_on=False))
            ax.set_title(f"{labels[i]} EXCLUDED\n" + textwrap.fill(reasons[i], 34),
                         fontsize=6, color="red")
        else:
            ax.set_title(labels[i], fontsize=8)
        ax.set_axis_off()
    ax = fig.add_subplot(grid[rows, :], projection="3d")
    cams = np.asarray(cameras, np.float64)
    depth = 0.25 * float(np.median(np.linalg.norm(cams[:, :3, 3], axis=1)))
    colours = plt.cm.viridis(np.linspace(0, 1, len(cams)))
    segments, seg_colours = [], []
    for c, K, col in zip(cams, intrinsics, colours):
        lines = _frustum_lines(c, np.asarray(K), image_size, depth)
        segments.extend(lines)
        seg_colours.extend([col] * len(lines))
    # plot with y up and z towards the viewer so the head looks upright: (x, z, -y)
    view = lambda p: np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)
    ax.add_collection3d(Line3DCollection(view(np.array(segments)), colors=seg_colours,
                                         linewidths=0.6))
    ax.plot(*view(cams[:, :3, 3]).T, color="k", linewidth=0.8)
    box = np.asarray(scene_aabb, np.float64).reshape(2, 3)
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1)
                        for k in (0, 1)])
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8)
             if bin(a ^ b).count("1") == 1]
    ax.add_collection3d(Line3DCollection(view(corners[np.array(edges)]), colors="grey",
                                         linewidths=0.5))
    if head_points is not None:
        hp = view(np.asarray(head_points))
        ax.scatter(hp[:, 0], hp[:, 1], hp[:, 2], s=0.5, c="tab:red")
    everything = np.concatenate([view(cams[:, :3, 3]), view(corners)])
    centre = (everything.max(0) + everything.min(0)) / 2
    radius = float((everything.max(0) - everything.min(0)).max()) / 2
    ax.set_xlim(centre[0] - radius, centre[0] + radius)
    ax.set_ylim(centre[1] - radius, centre[1] + radius)
    ax.set_zlim(centre[2] - radius, centre[2] + radius)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_zlabel("-y (m)")
    ax.set_title("cameras in the head frame (colour: frame order), scene box, face model",
                 fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
