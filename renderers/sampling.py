"""Bilinear image lookups, shared by the ray-casting renderer and by texturing code."""

from __future__ import annotations

import numpy as np


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, wrap_x: bool = False, wrap_y: bool = False) -> np.ndarray:
    """(N, C) float32 samples of ``img`` (H, W[, C]) at OpenCV pixel coordinates (x, y) (the centre
    of the top-left pixel is (0, 0)). Out-of-range neighbours wrap (``wrap_*``: a repeating
    texture, a panorama's 0/360 seam) or clamp to the border."""
    H, W = img.shape[:2]
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    if wrap_x:
        xa, xb = x0 % W, (x0 + 1) % W
    else:
        xa, xb = np.clip(x0, 0, W - 1), np.clip(x0 + 1, 0, W - 1)
    if wrap_y:
        ya, yb = y0 % H, (y0 + 1) % H
    else:
        ya, yb = np.clip(y0, 0, H - 1), np.clip(y0 + 1, 0, H - 1)
    im = img if img.ndim == 3 else img[..., None]
    fx, fy = fx[:, None], fy[:, None]
    top = im[ya, xa].astype(np.float32) * (1 - fx) + im[ya, xb].astype(np.float32) * fx
    bot = im[yb, xa].astype(np.float32) * (1 - fx) + im[yb, xb].astype(np.float32) * fx
    out = top * (1 - fy) + bot * fy
    return out if img.ndim == 3 else out[:, 0]


def texture_lookup(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 texture colour at OpenGL uv (v up, texel centres at (k + 0.5) / size, repeat wrap)."""
    tex = np.asarray(texture)[..., :3]
    H, W = tex.shape[:2]
    rgb = bilinear(tex, uv[:, 0] * W - 0.5, (1.0 - uv[:, 1]) * H - 0.5, wrap_x=True, wrap_y=True)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
