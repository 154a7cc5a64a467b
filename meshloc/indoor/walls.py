"""The floor plan's walls as the wall scan sees them (:mod:`meshloc.indoor.scan`): its horizontal lines by
height (:func:`plan_lines`), and truncated distance fields of them with the nearest wall's direction
(:class:`WallField`), sampled at many points at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from meshloc.meshes.floorplan import Room


def rotate_yaw(points: np.ndarray, yaw_deg: float | np.ndarray) -> np.ndarray:
    """Points of the yaw-0 frame turned to ``yaw_deg`` (the pose convention: yaw turns clockwise)."""
    a = -np.radians(np.asarray(yaw_deg, np.float64))
    c, s = np.cos(a), np.sin(a)
    x, y = points[..., 0], points[..., 1]
    if np.ndim(a):
        return np.stack([c[:, None] * x - s[:, None] * y, s[:, None] * x + c[:, None] * y], axis=-1)
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


@dataclass(eq=False)
class WallField:
    """1 - (min(d, tau) / tau)^2 of the distance d to the nearest wall, on a grid (row = y, column = x),
    and that wall's direction (radians, mod pi)."""

    value: np.ndarray  # (H, W) float32
    angle: np.ndarray  # (H, W) float32
    origin: np.ndarray  # world (x, y) of pixel (0, 0)'s centre
    res: float

    @classmethod
    def of_walls(cls, walls: Sequence[np.ndarray], lo: np.ndarray, hi: np.ndarray, res: float,
                 tau: float) -> "WallField":
        """``walls``: polylines (K, 2), closed or not, drawn between ``lo`` and ``hi`` (world metres)."""
        from scipy import ndimage

        W, H = (np.ceil((hi - lo) / res).astype(int) + 1)
        img = np.full((H, W), 255, np.uint8)
        ang = np.zeros((H, W), np.float32)
        for w in walls:
            w = np.asarray(w, np.float64)
            for a, b in zip(w[:-1], w[1:]):
                if np.allclose(a, b):
                    continue
                p0, p1 = (tuple(int(v) for v in np.round((e - lo) / res * 16)) for e in (a, b))  # 4 fractional bits
                # the same pixels in both images: the line, and its direction
                cv2.line(img, p0, p1, 0, 1, cv2.LINE_8, shift=4)
                cv2.line(ang, p0, p1, float(np.arctan2(b[1] - a[1], b[0] - a[0]) % np.pi), 1, cv2.LINE_8, shift=4)
        d, (iy, ix) = ndimage.distance_transform_edt(img > 0, return_indices=True)
        d = d * res
        return cls((1.0 - (np.minimum(d, tau) / tau) ** 2).astype(np.float32), ang[iy, ix],
                   np.asarray(lo, np.float64), res)

    def sample(self, xy: np.ndarray, with_angle: bool = False):
        """Bilinear values at world points (..., 2), 0 outside the grid (and the nearest wall's direction
        there, nearest pixel, when ``with_angle``)."""
        shape = xy.shape[:-1]
        uv = ((xy.reshape(-1, 2) - self.origin) / self.res).astype(np.float32)
        # cv2.remap wants maps under 32767 wide: (rows, 1024)
        n = len(uv)
        pad = (-n) % 1024
        mx = np.concatenate([uv[:, 0], np.full(pad, -10, np.float32)]).reshape(-1, 1024)
        my = np.concatenate([uv[:, 1], np.full(pad, -10, np.float32)]).reshape(-1, 1024)
        val = cv2.remap(self.value, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        val = val.reshape(-1)[:n].reshape(shape)
        ang = cv2.remap(self.angle, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE) if with_angle else None
        return (val, ang.reshape(-1)[:n].reshape(shape)) if with_angle else val


def plan_lines(rooms: Sequence[Room], merge_m: float = 0.02) -> dict[float, list[np.ndarray]]:
    """The floor plan's horizontal lines by height: every wall at the floor (z = 0) and at its room's
    ceiling, and the tops and bottoms of doors, windows and openings strictly between the two (the lines
    that tell a room from itself turned around). Heights within ``merge_m`` share one plane."""
    by_z: dict[float, list[np.ndarray]] = {}

    def add(z: float, line: np.ndarray) -> None:
        key = next((k for k in by_z if abs(k - z) <= merge_m), round(float(z), 3))
        by_z.setdefault(key, []).append(np.asarray(line, np.float64))

    for r in rooms:
        for w in (np.asarray(p, np.float64) for p in [r.polygon, *r.internal]):
            w = np.vstack([w, w[:1]])  # closed
            add(0.0, w)
            add(r.ceiling_height, w)
        for o in r.objects:
            for z in (o.bottom, o.top):
                if 0.05 < z < r.ceiling_height - 0.05:
                    add(z, np.stack([o.p0, o.p1]))
    return by_z


def by_direction(walls: Sequence[np.ndarray], n: int) -> list[list[np.ndarray]]:
    """The walls' segments in ``n`` bins of direction (mod pi, bin k centred at k pi / n), each as a
    2-point polyline."""
    bins: list[list[np.ndarray]] = [[] for _ in range(n)]
    for w in walls:
        w = np.asarray(w, np.float64)
        for a, b in zip(w[:-1], w[1:]):
            if not np.allclose(a, b):
                k = int(np.round((np.arctan2(b[1] - a[1], b[0] - a[0]) % np.pi) / (np.pi / n))) % n
                bins[k].append(np.stack([a, b]))
    return bins


def direction_weights(theta: np.ndarray, n: int) -> np.ndarray:
    """(n, ...) soft shares of directions ``theta`` (radians, mod pi) in :func:`by_direction`'s bins: the
    two nearest bins share a direction, cos(pi/2 x) against cos(pi/2 (1 - x)), normalized to sum 1."""
    step = np.pi / n
    d = (theta[None] - (np.arange(n) * step).reshape((n,) + (1,) * np.ndim(theta)) + np.pi / 2) % np.pi - np.pi / 2
    x = np.abs(d) / step
    a = np.where(x < 1.0, np.cos(np.pi / 2 * np.minimum(x, 1.0)), 0.0)
    return a / a.sum(axis=0, keepdims=True)
