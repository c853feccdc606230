"""A named landmark layout and its semantic groups (which points are rigid, which expressive).

Pose estimation needs to know which landmarks do not move with expression (forehead, nose
bridge, temples, ears): the rigid fit and the SVD correction use only those. Any landmark source
(the synthetic head, MediaPipe's 478 points) describes its layout with one of these.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Tuple

import numpy as np

from framework.core.errors import InputError


@dataclass(frozen=True)
class LandmarkSet:
    """``names[i]`` names landmark ``i``; ``groups`` maps a group name to landmark indices.

    Every layout has a ``stable`` group (at least 3 non-collinear points). Other usual groups:
    ``eyes``, ``brows``, ``mouth``, ``jaw``, ``nose``, ``ears``, ``cheeks``.
    """

    name: str
    names: Tuple[str, ...]
    groups: Dict[str, Tuple[int, ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(set(self.names)) != len(self.names):
            raise InputError(f"landmark set '{self.name}': landmark names are not unique")
        for group, idx in self.groups.items():
            if any(not 0 <= i < len(self.names) for i in idx):
                raise InputError(f"landmark set '{self.name}': group '{group}' has an index "
                                 f"outside [0, {len(self.names)})")
        if len(self.groups.get("stable", ())) < 3:
            raise InputError(f"landmark set '{self.name}': needs a 'stable' group of at least "
                             "3 landmarks for rigid fits")

    @property
    def count(self) -> int:
        return len(self.names)

    @property
    def stable(self) -> np.ndarray:
        return self.indices("stable")

    def indices(self, group: str) -> np.ndarray:
        if group not in self.groups:
            raise InputError(f"landmark set '{self.name}' has no group '{group}'; groups: "
                             f"{', '.join(sorted(self.groups))}")
        return np.asarray(self.groups[group], dtype=np.int64)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise InputError(f"landmark set '{self.name}' has no landmark '{name}'") from None
