"""Lift 2D keypoints of a rendered view to 3D world points through the render's depth buffer.

Depth follows DESIGN.md: z-depth along the optical axis for pinhole cameras, ray distance
for EQUIRECTANGULAR ones, 0 or NaN where nothing was hit. Keypoints are COLMAP pixel
coordinates, so pixel (row i, col j) holds the depth sampled at (j + 0.5, i + 0.5).

Depth is interpolated bilinearly in *inverse* depth: for a pinhole camera 1/z is an affine
function of (u, v) on any plane, so the interpolation is exact on planar facets (bilinear
z-depth is not). A keypoint is kept only when its 2x2 neighbourhood of pixel centres is all
hit (and allowed by ``mask``) and the four depths agree within ``max_rel_jump``: one that
straddles an occlusion edge would otherwise get a depth in thin air between two surfaces.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose


class LiftReason(IntEnum):
    """Why a keypoint was (not) lifted; stored as int8 codes in :attr:`Lifted.reason`."""

    OK = 0
    OUTSIDE = 1  # keypoint outside the image
    MISS = 2  # a neighbouring pixel hit nothing (sky, background)
    DISCONTINUITY = 3  # neighbouring depths disagree: an occlusion edge
    MASKED = 4  # a neighbouring pixel is excluded by the caller's mask


@dataclass(frozen=True)
class Lifted:
    """Keypoints lifted to the world frame; rows align with the input keypoints."""

    points3d: np.ndarray  # (N, 3) float64 world coordinates, NaN where not valid
    valid: np.ndarray  # (N,) bool
    reason: np.ndarray  # (N,) int8 LiftReason codes
    depth: np.ndarray  # (N,) interpolated depth (z-depth or ray distance), NaN where not valid

    def __len__(self) -> int:
        return len(self.valid)

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())

    def counts(self) -> dict[str, int]:
        """Number of keypoints per reason, e.g. ``{"ok": 812, "miss": 40, ...}`` (for the funnel)."""
        return {r.name.lower(): int(np.sum(self.reason == r)) for r in LiftReason}


def lift_keypoints(keypoints: np.ndarray, depth: np.ndarray, camera: Camera, pose: Pose, *,
                   max_rel_jump: float = 0.05, mask: np.ndarray | None = None) -> Lifted:
    """Lift keypoints (N, 2) of a render through its depth (H, W) to world points.

    ``camera`` and ``pose`` (world -> camera) are those the depth was rendered with.
    ``max_rel_jump``: the largest accepted max/min - 1 of the four neighbouring depths.
    ``mask``: optional (H, W) bool, True where a pixel may be used (e.g. not vegetation).
    Keypoints within half a pixel of the border use the nearest 2x2 block, extrapolated
    linearly (still exact on planes); equirectangular columns wrap around the seam.
    """
    kp = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    depth = np.asarray(depth)
    H, W = camera.height, camera.width
    if depth.shape != (H, W):
        raise ValueError(f"depth has shape {depth.shape}, camera expects {(H, W)}")
    if H < 2 or W < 2:
        raise ValueError(f"lifting needs an image of at least 2x2 pixels, got {W}x{H}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (H, W):
            raise ValueError(f"mask has shape {mask.shape}, camera expects {(H, W)}")
    if not max_rel_jump >= 0:
        raise ValueError(f"max_rel_jump must be >= 0, got {max_rel_jump}")

    n = len(kp)
    reason = np.full(n, LiftReason.OK, dtype=np.int8)
    u, v = kp[:, 0], kp[:, 1]
    finite = np.isfinite(u) & np.isfinite(v)
    inside = finite & (v >= 0) & (v <= H)
    inside &= (u >= 0) & (u <= W)
    reason[~inside] = LiftReason.OUTSIDE
    us, vs = np.where(inside, u, 0.5), np.where(inside, v, 0.5)

    # top-left pixel of the 2x2 block of pixel centres around (u, v), and bilinear weights
    r0 = np.clip(np.floor(vs - 0.5), 0, H - 2).astype(np.int64)
    b = vs - 0.5 - r0
    if camera.is_panorama:
        c0 = np.floor(us - 0.5).astype(np.int64)
        a = us - 0.5 - c0
        c0 %= W
        c1 = (c0 + 1) % W  # the seam: column W-1 neighbours column 0
    else:
        c0 = np.clip(np.floor(us - 0.5), 0, W - 2).astype(np.int64)
        a = us - 0.5 - c0
        c1 = c0 + 1
    r1 = r0 + 1

    d = np.stack([depth[r0, c0], depth[r0, c1], depth[r1, c0], depth[r1, c1]], axis=1).astype(np.float64)
    hit = np.all(np.isfinite(d) & (d > 0), axis=1)
    reason[inside & ~hit] = LiftReason.MISS
    if mask is not None:
        allowed = mask[r0, c0] & mask[r0, c1] & mask[r1, c0] & mask[r1, c1]
        reason[inside & hit & ~allowed] = LiftReason.MASKED
    ok = reason == LiftReason.OK

    dsafe = np.where(ok[:, None], d, 1.0)
    spread = dsafe.max(axis=1) / dsafe.min(axis=1) - 1.0
    jump = ok & (spread > max_rel_jump)
    reason[jump] = LiftReason.DISCONTINUITY
    ok &= ~jump

    inv = 1.0 / dsafe
    w = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b], axis=1)
    z = 1.0 / np.sum(w * inv, axis=1)

    points = np.full((n, 3), np.nan)
    zout = np.full(n, np.nan)
    if ok.any():
        # pinhole rays have z = 1 (times z-depth); panorama rays are unit (times distance)
        rays = camera.unproject(kp[ok])
        X_cam = rays * z[ok, None]
        points[ok] = (X_cam - pose.t) @ pose.R  # R^T (X_cam - t), row-wise
        zout[ok] = z[ok]
    return Lifted(points3d=points, valid=ok, reason=reason, depth=zout)
