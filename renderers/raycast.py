"""First-hit ray casting with Embree: a service of its own (map building, texturing, synthetic
scenes use it), and the core of the ``embree`` renderer.

>>> caster = RayCaster(mesh)                         # BVH built once, here
>>> hits = caster.intersect(origins, directions)     # t, face_id, barycentrics
>>> dist, face = caster.cast(origins, directions)    # metric distance along each ray
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from renderers.mesh import Mesh, face_normals

_CHUNK = 1 << 20  # rays per embree call (bounds the float32 copies)


@dataclass(frozen=True)
class RayHits:
    """First hits of a batch of rays."""

    t: np.ndarray  # (N,) float64 ray parameter (in units of the direction's length), inf = miss
    face_id: np.ndarray  # (N,) int64 global face id, -1 = miss
    bary: np.ndarray  # (N, 2) float64 (b1, b2): hit = (1-b1-b2) v0 + b1 v1 + b2 v2

    @property
    def hit(self) -> np.ndarray:
        return self.face_id >= 0


class RayCaster:
    """First-hit ray casting against a whole :class:`~renderers.mesh.Mesh` or a (vertices, faces) pair."""

    def __init__(self, mesh: Mesh | tuple[np.ndarray, np.ndarray]) -> None:
        verts, faces = mesh.merged if isinstance(mesh, Mesh) else mesh
        self.vertices = np.asarray(verts, np.float32).reshape(-1, 3)
        self.faces = np.asarray(faces, np.int32).reshape(-1, 3)
        self.n_faces = len(self.faces)
        self.normals = mesh.normals if isinstance(mesh, Mesh) else face_normals(self.vertices, self.faces)[0]
        v0 = self.vertices[self.faces[:, 0]].astype(np.float64) if self.n_faces else np.zeros((0, 3))
        self.offsets = np.einsum("ij,ij->i", self.normals, v0)  # plane n . X = offset of each face
        self._scene = rtcore_scene.EmbreeScene()
        if self.n_faces:
            TriangleMesh(self._scene, np.ascontiguousarray(self.vertices), np.ascontiguousarray(self.faces))

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First hit of ``origins + t * directions`` (t > 0), t refined in float64."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if len(o) == 1 and len(d) > 1:
            o = np.broadcast_to(o, d.shape)
        if o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        n = len(d)
        t = np.full(n, np.inf)
        fid = np.full(n, -1, np.int64)
        bary = np.zeros((n, 2))
        if self.n_faces == 0 or n == 0:
            return RayHits(t, fid, bary)
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            res = self._scene.run(np.ascontiguousarray(o[s:e], np.float32),
                                  np.ascontiguousarray(d[s:e], np.float32), output=1)
            hit = res["primID"] >= 0
            fid[s:e] = np.where(hit, res["primID"], -1)
            t[s:e] = np.where(hit, res["tfar"], np.inf)
            bary[s:e, 0], bary[s:e, 1] = res["u"], res["v"]
        # Embree works in float32; intersect the hit face's plane again in float64.
        h = fid >= 0
        if h.any():
            n_f = self.normals[fid[h]]
            denom = np.einsum("ij,ij->i", n_f, d[h])
            ok = np.abs(denom) > 1e-9 * np.linalg.norm(d[h], axis=1)
            t64 = (self.offsets[fid[h]] - np.einsum("ij,ij->i", n_f, o[h])) / np.where(ok, denom, 1)
            th = t[h]
            close = ok & (np.abs(t64 - th) <= 1e-4 * th + 1e-4)
            t[h] = np.where(close, t64, th)
        return RayHits(t, fid, bary)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,) float64 metres, inf = miss; face_id (N,) int64, -1 = miss).

        Directions need not be unit: the distance is metric along the ray.
        """
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        lens = np.linalg.norm(d, axis=1)
        if np.any(lens == 0):
            raise ValueError("ray directions must be non-zero")
        hits = self.intersect(origins, d / lens[:, None])
        return hits.t, hits.face_id
