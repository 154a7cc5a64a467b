"""Verification of a panoramic pose by render-and-compare, independent of the PnP inliers.

PnP inliers say that many matches agree on *a* pose; they cannot say that the candidate
panorama they came from shows the query's place (a room with repeated texture, or a wrong
candidate whose few consistent matches fit a pose by chance). So before a pose is ``ok`` a
panorama is rendered at it and compared with the query, by the column rings of
:mod:`meshloc.indoor.rings` (Lab colour and lightness edges; on the render also the mesh's
structure edges: wall, floor, ceiling and door boundaries, which an empty room's photo shows
most): their masked NCC over every cyclic column shift (a turn about the vertical). At the
right pose the render is the query's view, so the best shift is near zero and its score
stands out from the scores of the turned render (``margin``: the score at zero shift minus
the best score more than ``far_deg`` away). The thresholds are chosen in
``benchmarks/panoramic_verify.py`` (see the README).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.rings import RingSpec

VERIFY_FAILED = "verification failed"


@dataclass(frozen=True)
class RenderCheckConfig:
    """When a render at the pose counts as the query's view.

    The thresholds: benchmarks/panoramic_verify.py on the ZInD tour's seed-1 folds (not the
    reported seed 0), the strictest grid point that refuses every wrong pose (> 1 m) with 20 or
    more PnP inliers (10 below the eval's gate) at the least loss of right top-1 poses (1 of 20)."""

    width: int = 256  # render width (equirectangular, height = width / 2)
    ring: RingSpec = field(default_factory=lambda: RingSpec(width=256, columns=128, bands=16, label_weight=0.0))
    max_yaw_deg: float = 8.0  # the best shift must be this close to the pose's own heading
    min_score: float = 0.3  # masked NCC at zero shift
    min_margin: float = 0.15  # score at zero shift minus the best score more than far_deg away
    far_deg: float = 45.0

    def __post_init__(self) -> None:
        if self.width < 32 or self.ring.width != self.width:
            raise ValueError(f"RenderCheckConfig: width >= 32 and ring.width == width needed; got {self}")
        if not (0 < self.max_yaw_deg < self.far_deg < 180):
            raise ValueError(f"RenderCheckConfig: need 0 < max_yaw_deg < far_deg < 180; got {self}")


@dataclass(frozen=True)
class RenderCheck:
    """The comparison of the query with a render at the pose; ``reason`` is None when it passes."""

    score: float  # masked NCC at zero shift
    best_shift_deg: float  # signed yaw of the best shift
    best_score: float
    far_score: float  # best score more than far_deg from zero
    reason: str | None
    seconds: float = 0.0

    @property
    def margin(self) -> float:
        return self.score - self.far_score

    def to_json(self) -> dict:
        return {"score": round(self.score, 4), "best_shift_deg": round(self.best_shift_deg, 2),
                "best_score": round(self.best_score, 4), "far_score": round(self.far_score, 4),
                "reason": self.reason}


class RenderChecker:
    """Renders at a pose and compares with the query panorama (one renderer, built by the caller)."""

    def __init__(self, renderer, normals: np.ndarray, config: RenderCheckConfig = RenderCheckConfig()) -> None:
        self.renderer, self.normals, self.config = renderer, normals, config
        self.camera = Camera.equirectangular(config.width)

    def compare(self, query: np.ndarray, query_camera: Camera, pose: Pose) -> tuple[np.ndarray, float]:
        """(masked NCC per column shift, degrees per column) of the query against the render at ``pose``."""
        from meshloc.indoor.database import panorama_ring
        from meshloc.indoor.rings import RingIndex, RingStats, query_ring

        spec = self.config.ring
        render = self.renderer.render(self.camera, pose)
        g = panorama_ring(spec, render, self.normals)
        q = query_ring(spec, query, query_camera)
        stats = RingStats.fit(spec, g.values[None])  # the render's own channel scales
        mask = q.mask & g.mask
        scores = RingIndex(stats.apply(g.values, g.mask)[None]).correlate(stats.apply(q.values, mask), mask)[0]
        return scores, spec.degrees_per_column

    def check(self, query: np.ndarray, query_camera: Camera, pose: Pose) -> RenderCheck:
        t0 = time.perf_counter()
        cfg = self.config
        scores, step = self.compare(query, query_camera, pose)
        shift = (np.arange(len(scores)) * step + 180.0) % 360.0 - 180.0  # signed yaw of every shift
        best = int(np.argmax(scores))
        far = np.abs(shift) > cfg.far_deg
        s0, best_s = float(scores[0]), float(scores[best])
        far_s = float(scores[far].max()) if far.any() else -1.0
        reason = None
        if abs(shift[best]) > cfg.max_yaw_deg:
            reason = f"{VERIFY_FAILED}: the render matches best turned by {shift[best]:.0f} deg"
        elif s0 < cfg.min_score:
            reason = f"{VERIFY_FAILED}: render similarity {s0:.2f} < {cfg.min_score:g}"
        elif s0 - far_s < cfg.min_margin:
            reason = f"{VERIFY_FAILED}: render similarity {s0:.2f} hardly above {far_s:.2f} turned"
        return RenderCheck(s0, float(shift[best]), best_s, far_s, reason, time.perf_counter() - t0)
