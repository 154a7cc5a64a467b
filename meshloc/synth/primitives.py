"""Small procedural scenes: the built-in example and building blocks for tests and the
synthetic city. Everything is deterministic for a seed and needs no files.

Textures are generated (smooth noise + coloured blocks) so that every surface has
non-repeating detail that local features can match.
"""

from __future__ import annotations

import numpy as np

from meshloc.geometry.scene import MeshPart, MeshScene


def noise_texture(rng: np.random.Generator, size: tuple[int, int] = (256, 256), octaves: int = 4,
                  base_color=None, blocks: int = 12) -> np.ndarray:
    """(H, W, 3) uint8 texture: multi-octave value noise tinted by a colour, plus random blocks."""
    import cv2

    h, w = size
    acc = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2 ** o
        coarse = rng.random((cells + 1, cells + 1)).astype(np.float32)
        acc += amp * cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.55
    acc /= total
    color = rng.uniform(60, 220, 3) if base_color is None else np.asarray(base_color, np.float32)
    img = (acc[..., None] * 1.3 - 0.15) * color[None, None, :]
    for _ in range(blocks):  # sharp-edged blobs give corners and edges to detect
        y0, x0 = rng.integers(0, h - 8), rng.integers(0, w - 8)
        bh, bw = rng.integers(4, max(5, h // 5)), rng.integers(4, max(5, w // 5))
        img[y0:y0 + bh, x0:x0 + bw] = rng.uniform(0, 255, 3)
    return np.clip(img, 0, 255).astype(np.uint8)


def textured_quad(name: str, corners: np.ndarray, texture: np.ndarray, label: int | None = None,
                  uv_repeat: tuple[float, float] = (1.0, 1.0)) -> MeshPart:
    """A planar quad (4 corners counter-clockwise seen from the front) with its own texture.

    corners[0] maps to texture bottom-left, corners[1] bottom-right, corners[2] top-right.
    """
    corners = np.asarray(corners, np.float64)
    ru, rv = uv_repeat
    uv = np.array([[0, 0], [ru, 0], [ru, rv], [0, rv]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    labels = None if label is None else np.full(2, label, np.int32)
    return MeshPart(name, corners, faces, uv=uv, texture=texture, face_labels=labels)


def textured_box(name: str, lo, hi, rng: np.random.Generator, texture_px: int = 256,
                 label: int | None = None) -> list[MeshPart]:
    """An axis-aligned box as five textured quads (four walls and a roof), outward facing."""
    (x0, y0, z0), (x1, y1, z1) = np.asarray(lo, float), np.asarray(hi, float)
    walls = [
        [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],  # south, faces -y
        [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],  # east, faces +x
        [(x1, y1, z0), (x0, y1, z0), (x0, y1, z1), (x1, y1, z1)],  # north, faces +y
        [(x0, y1, z0), (x0, y0, z0), (x0, y0, z1), (x0, y1, z1)],  # west, faces -x
        [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],  # roof, faces +z
    ]
    parts = []
    for k, c in enumerate(walls):
        edge = np.linalg.norm(np.subtract(c[1], c[0]))
        height = np.linalg.norm(np.subtract(c[3], c[0]))
        aspect = max(edge, 1e-3) / max(height, 1e-3)
        tw = int(np.clip(texture_px * aspect, 32, 4 * texture_px))
        tex = noise_texture(rng, (texture_px, tw))
        parts.append(textured_quad(f"{name}_{k}", np.array(c), tex, label))
    return parts


def example_scene(seed: int = 0) -> MeshScene:
    """The built-in example: a textured ground plane (40 x 40 m) with a few buildings.

    Not georeferenced (crs None). Good views: from (0, -15, 1.6) looking north.
    """
    rng = np.random.default_rng(seed)
    parts = [textured_quad("ground", np.array([(-20, -20, 0), (20, -20, 0), (20, 20, 0), (-20, 20, 0)], float),
                           noise_texture(rng, (512, 512), base_color=(120, 120, 110), blocks=60), label=0)]
    boxes = [((-12, 2, 0), (-4, 10, 9)), ((-2, 5, 0), (5, 12, 14)), ((7, 0, 0), (14, 6, 6)),
             ((8, 10, 0), (16, 17, 11)), ((-14, -12, 0), (-7, -5, 5))]
    for i, (lo, hi) in enumerate(boxes):
        parts += textured_box(f"building{i}", lo, hi, rng, label=2)
    return MeshScene(parts)
