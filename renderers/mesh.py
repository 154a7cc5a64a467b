"""The mesh arrays every renderer and the ray caster consume.

A :class:`Mesh` is a list of :class:`MeshPart` (one per mesh file / material), each with
float32 vertices in one metric frame, int32 triangles and exactly one appearance source
(texture + uv, vertex colours or face colours). Face ids are global across the mesh: part
k's faces are numbered from ``part.face_offset``. Applications extend :class:`Mesh`
(meshloc's ``MeshScene`` adds the CRS origin, label names and source files).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


FALLBACK_GREY = 180  # what a part without any appearance source looks like


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit normals (F, 3) float64, areas (F,)) of triangles; degenerate faces get a zero normal."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    ln = np.linalg.norm(n, axis=1)
    unit = np.where(ln[:, None] > 0, n / np.where(ln > 0, ln, 1.0)[:, None], 0.0)
    return unit, 0.5 * ln


def index_groups(keys: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(key, indices) of each distinct value of an int array, keys ascending, indices in order:
    one stable sort, then a slice per key (a mask per key would scan the whole array each time)."""
    keys = np.asarray(keys)
    order = np.argsort(keys, kind="stable")
    srt = keys[order]
    if not len(srt):
        return []
    starts = np.flatnonzero(np.r_[True, srt[1:] != srt[:-1]])
    return [(int(srt[s]), order[s:e]) for s, e in zip(starts, np.r_[starts[1:], len(srt)])]


@dataclass(eq=False)
class MeshPart:
    """One renderable piece: geometry plus exactly one appearance source (texture or colours)."""

    name: str
    vertices: np.ndarray  # (V, 3) float32
    faces: np.ndarray  # (F, 3) int32
    uv: np.ndarray | None = None  # (V, 2) float32, OpenGL convention (v up, origin bottom-left)
    texture: np.ndarray | None = None  # (H, W, 3) uint8, row 0 = top of the image
    colors: np.ndarray | None = None  # (V, 3) uint8 vertex colours
    face_colors: np.ndarray | None = None  # (F, 3) uint8 per-face colours
    face_labels: np.ndarray | None = None  # (F,) int32 semantic labels, -1 = none
    face_offset: int = 0

    def __post_init__(self) -> None:
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float32).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int32).reshape(-1, 3)
        if self.uv is not None:
            self.uv = np.ascontiguousarray(self.uv, dtype=np.float32).reshape(-1, 2)
        if self.face_labels is not None:
            self.face_labels = np.asarray(self.face_labels, dtype=np.int32).reshape(-1)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @property
    def appearance(self) -> str:
        """Which colour source the part uses: 'texture', 'vertex', 'face' or 'none' (grey)."""
        if self.texture is not None and self.uv is not None:
            return "texture"
        if self.colors is not None:
            return "vertex"
        if self.face_colors is not None:
            return "face"
        return "none"

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        v = self.vertices.astype(np.float64)
        fn = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], fn)
        n = np.linalg.norm(vn, axis=1, keepdims=True)
        return (vn / np.where(n > 0, n, 1)).astype(np.float32)

    def colour_at(self, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """(N, 3) uint8 colour at barycentric weights ``bary`` (N, 3) of this part's faces ``face``:
        bilinear texture at the interpolated uv, interpolated vertex colours, the face colour,
        or grey (the same precedence as :attr:`appearance`)."""
        w = np.asarray(bary, np.float64)
        return self.colour_at_weights(face, w[:, 0], w[:, 1], w[:, 2])

    def colour_at_weights(self, face: np.ndarray, w0: np.ndarray, w1: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """:meth:`colour_at` with the three weights as separate (N,) arrays (the renderers' form)."""
        face = np.asarray(face, dtype=np.int64)
        if len(face) == 0:
            return np.zeros((0, 3), np.uint8)
        kind = self.appearance
        if kind == "face":
            return np.asarray(self.face_colors[face, :3], np.uint8)
        if kind == "texture":
            from renderers.sampling import texture_lookup

            # one gather of the face's three uv pairs (a (F, 6) table) per pixel: on a large mesh
            # every gather is a cache miss, and a vertex lookup per corner would cost three more
            fu = np.ascontiguousarray(np.take(self._face_uv, face, axis=0).T, np.float64)  # (6, N) rows
            u = w0 * fu[0] + w1 * fu[2] + w2 * fu[4]
            v = w0 * fu[1] + w1 * fu[3] + w2 * fu[5]
            return texture_lookup(self.texture, u, v)
        tri = np.take(self.faces, face, axis=0)
        rgb = self.vertex_rgb().astype(np.float64)
        col = sum(w[:, None] * np.take(rgb, tri[:, k], axis=0) for k, w in enumerate((w0, w1, w2)))
        return np.clip(np.rint(col), 0, 255).astype(np.uint8)

    @cached_property
    def _face_uv(self) -> np.ndarray:
        """(F, 6) float32: (u0, v0, u1, v1, u2, v2) of each face's corners."""
        return np.ascontiguousarray(self.uv[self.faces].reshape(-1, 6), np.float32)

    def vertex_rgb(self) -> np.ndarray:
        """(V, 3) uint8 colours for backends that cannot sample textures per pixel (fallback grey)."""
        if self.colors is not None:
            return np.asarray(self.colors[:, :3], dtype=np.uint8)
        return np.full((len(self.vertices), 3), FALLBACK_GREY, np.uint8)


@dataclass(eq=False)
class Mesh:
    """All the parts of a scene, in one metric frame; face ids numbered across parts."""

    parts: list[MeshPart]

    def __post_init__(self) -> None:
        offset = 0
        for p in self.parts:
            p.face_offset = offset
            offset += p.n_faces

    @property
    def n_faces(self) -> int:
        return sum(p.n_faces for p in self.parts)

    @property
    def has_labels(self) -> bool:
        return any(p.face_labels is not None for p in self.parts)

    @cached_property
    def bounds(self) -> np.ndarray:
        """(2, 3) axis-aligned bounding box."""
        v = np.concatenate([p.vertices for p in self.parts])
        return np.stack([v.min(0), v.max(0)]).astype(np.float64)

    @cached_property
    def merged(self) -> tuple[np.ndarray, np.ndarray]:
        """All vertices (float32) and faces (int32, global ids in order) as one triangle soup."""
        verts, faces, base = [], [], 0
        for p in self.parts:
            verts.append(p.vertices)
            faces.append(p.faces + base)
            base += len(p.vertices)
        return np.concatenate(verts), np.concatenate(faces).astype(np.int32)

    @cached_property
    def face_labels(self) -> np.ndarray:
        """(F,) int32 semantic label per global face id (-1 where a part has none)."""
        out = [p.face_labels if p.face_labels is not None else np.full(p.n_faces, -1, np.int32)
               for p in self.parts]
        return np.concatenate(out).astype(np.int32)

    @cached_property
    def normals(self) -> np.ndarray:
        """(F, 3) float64 unit normal per global face id (zero for degenerate faces)."""
        v, f = self.merged
        return face_normals(v, f)[0]
