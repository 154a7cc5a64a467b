"""One query as the localizer sees it: image, camera, prior, gravity; and the checks on it.

A query the localizer cannot even attempt raises :class:`LocalizationError`, whose
``reason`` is the canonical no_fix reason (``no prior``, ``bad input``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from meshloc.datasets import Prior
from meshloc.errors import InputError, MeshlocError
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.util.images import check_rgb, read_rgb


class LocalizationError(MeshlocError):
    """A query the localizer cannot even attempt; ``reason`` is the canonical no_fix reason."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


@dataclass(frozen=True, eq=False)
class QueryPackage:
    """Everything known about one query. ``gravity``: world down (-z) in the camera frame."""

    name: str
    image: np.ndarray  # RGB uint8, the size of ``camera``
    camera: Camera
    prior: Prior | None = None
    gravity: np.ndarray | None = None
    gt_pose: Pose | None = None  # only for the funnel instrumentation and the oracle strategy

    def __post_init__(self) -> None:
        check_query_image(self.image, self.camera, self.name)
        if self.gravity is not None:
            g = np.asarray(self.gravity, np.float64).reshape(-1)
            if g.shape != (3,) or not np.all(np.isfinite(g)) or np.linalg.norm(g) == 0:
                raise InputError(None, f"query {self.name!r}: gravity must be 3 finite numbers, not all 0")
            object.__setattr__(self, "gravity", g / np.linalg.norm(g))


def read_query_image(path: str | Path) -> np.ndarray:
    """RGB uint8 image in its stored layout (EXIF rotation ignored, as dataset validation reads
    sizes); InputError naming the file when it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "query image not found")
    return read_rgb(path)


def check_query_image(image: np.ndarray, camera: Camera, where: str | Path | None = None) -> None:
    check_rgb(image, where, "query image")
    h, w = image.shape[:2]
    if (w, h) != camera.size:
        raise InputError(where, f"image is {w}x{h} but its camera says {camera.width}x{camera.height} "
                                f"({camera.to_colmap()})")
    if camera.is_panorama:
        raise InputError(where, "the outdoor localizer needs a perspective camera, got EQUIRECTANGULAR")


def has_xy(prior: Prior | None) -> bool:
    """Whether a prior gives a finite local position."""
    return prior is not None and prior.local_xyz is not None and bool(np.all(np.isfinite(prior.local_xyz[:2])))
