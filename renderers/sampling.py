"""Bilinear image lookups, shared by the ray-casting renderer and by texturing code.

One sampler, OpenCV's ``remap``: its bilinear weights step in 1/32 of a pixel, as GPU
samplers do, so the ray-cast textures match what the GL backends draw.
"""

from __future__ import annotations

import numpy as np

_ROW = 1024  # samples are laid out 1024 to a row: remap's maps must stay under 32767 rows and columns
_MAX_ROWS = 32000


def bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray, wrap_x: bool = False, wrap_y: bool = False,
             dtype=np.float32) -> np.ndarray:
    """(N, C) samples of ``img`` (H, W, C) uint8 at OpenCV pixel coordinates (x, y) (the centre of
    the top-left pixel is (0, 0)), float32 (or ``dtype``: remap's own rounded uint8 for uint8
    images). Neighbours beyond an edge wrap around (``wrap_*``: a repeating texture, a
    panorama's 0/360 seam) or repeat the border pixel."""
    import cv2

    H, W = img.shape[:2]
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    # clamping the coordinate of a non-wrapping axis is the same as replicating its border pixels
    if not wrap_x:
        x = np.clip(x, 0.0, W - 1.0)
    if not wrap_y:
        y = np.clip(y, 0.0, H - 1.0)
    n = len(x)
    rows = -(-n // _ROW)
    mx = np.zeros(rows * _ROW, np.float32)
    my = np.zeros(rows * _ROW, np.float32)
    mx[:n], my[:n] = x, y
    src = img if img.ndim == 3 else img[..., None]
    out = np.empty((rows * _ROW, src.shape[2]), dtype)
    for r0 in range(0, rows, _MAX_ROWS):
        sl = slice(r0 * _ROW, min(rows, r0 + _MAX_ROWS) * _ROW)
        got = cv2.remap(src, mx[sl].reshape(-1, _ROW), my[sl].reshape(-1, _ROW), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_WRAP)
        out[sl] = got.reshape(-1, src.shape[2])
    return out[:n]


def texture_lookup(texture: np.ndarray, uv: np.ndarray, v: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) uint8 texture colour at OpenGL uv (v up, texel centres at (k + 0.5) / size, repeat
    wrap); ``uv`` is (N, 2), or the (N,) u column with ``v`` the v column."""
    tex = texture if (texture.ndim == 3 and texture.shape[2] == 3 and texture.dtype == np.uint8
                      and texture.flags.c_contiguous) else np.ascontiguousarray(np.asarray(texture)[..., :3], np.uint8)
    H, W = tex.shape[:2]
    u = uv[:, 0] if v is None else uv
    v = uv[:, 1] if v is None else v
    return bilinear(tex, u * W - 0.5, (1.0 - v) * H - 0.5, wrap_x=True, wrap_y=True, dtype=np.uint8)
