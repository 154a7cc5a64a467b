"""The in-memory mesh scene that every renderer and ray caster consumes.

Geometry is stored in the *local* frame (metres, z up) as float32, after the float64 shift
by ``origin`` (``crs_xyz = local_xyz + origin``) done by the loader, so that vertex buffers
keep sub-centimetre precision at 10^6 m coordinates.

A scene is a list of parts (one per mesh file / material). Face ids are global across the
scene: part k's faces are numbered from ``part.face_offset``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

# Default semantic label names (indoor meshes); label -1 means "none".
SEMANTIC_LABELS: dict[int, str] = {
    0: "floor", 1: "ceiling", 2: "wall", 3: "door", 4: "window", 5: "opening", 6: "object",
}


@dataclass(eq=False)
class MeshPart:
    """One renderable piece: geometry plus exactly one appearance source (texture or colours)."""

    name: str
    vertices: np.ndarray  # (V, 3) float32, local frame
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

    @cached_property
    def vertex_normals(self) -> np.ndarray:
        v = self.vertices.astype(np.float64)
        fn = np.cross(v[self.faces[:, 1]] - v[self.faces[:, 0]], v[self.faces[:, 2]] - v[self.faces[:, 0]])
        vn = np.zeros_like(v)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], fn)
        n = np.linalg.norm(vn, axis=1, keepdims=True)
        return (vn / np.where(n > 0, n, 1)).astype(np.float32)

    def vertex_rgb(self) -> np.ndarray:
        """(V, 3) uint8 colours for backends that cannot sample textures per pixel (fallback grey)."""
        if self.colors is not None:
            return np.asarray(self.colors[:, :3], dtype=np.uint8)
        return np.full((len(self.vertices), 3), 180, np.uint8)


@dataclass(eq=False)
class MeshScene:
    """All the parts of a map, in one local frame."""

    parts: list[MeshPart]
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # float64, CRS offset
    crs: str | None = None
    label_names: dict[int, str] = field(default_factory=lambda: dict(SEMANTIC_LABELS))
    source: list[str] = field(default_factory=list)  # files it was loaded from

    def __post_init__(self) -> None:
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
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
        """(2, 3) local axis-aligned bounding box."""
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
