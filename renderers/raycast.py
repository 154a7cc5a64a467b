"""First-hit ray casting: a service of its own (map building, texturing, synthetic scenes use
it), and the core of the ``embree`` and ``open3d`` renderers.

>>> caster = RayCaster(mesh)                         # BVH built once, here
>>> hits = caster.intersect(origins, directions)     # t, face_id, barycentrics
>>> dist, face = caster.cast(origins, directions)    # metric distance along each ray

Two engines trace the rays, with the same results (tests/test_renderers.py):

- ``embree`` (embreex): single rays from a Python-held loop, one core;
- ``open3d`` (Open3D's ``RaycastingScene``, the optional extra ``meshloc[open3d]``): ray
  packets on every core. The faster of the two once meshes are large.

Both trace in float32; ``intersect`` then intersects each hit face's plane again in float64,
so depths agree to far below a millimetre whatever the engine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from renderers.mesh import Mesh, face_normals

_CHUNK = 1 << 20  # rays per engine call (bounds the float32 copies)
ENGINES = ("embree", "open3d")
_O3D_MISS = 4294967295  # RaycastingScene's invalid primitive id (uint32 max)


def open3d_available() -> bool:
    try:
        import open3d  # noqa: F401
    except ImportError:
        return False
    return True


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

    def __init__(self, mesh: Mesh | tuple[np.ndarray, np.ndarray], engine: str = "embree") -> None:
        if engine not in ENGINES:
            raise ValueError(f"unknown ray-casting engine {engine!r}; expected one of {', '.join(ENGINES)}")
        self.engine = engine
        verts, faces = mesh.merged if isinstance(mesh, Mesh) else mesh
        self.vertices = np.asarray(verts, np.float32).reshape(-1, 3)
        self.faces = np.asarray(faces, np.int32).reshape(-1, 3)
        self.n_faces = len(self.faces)
        self.normals = mesh.normals if isinstance(mesh, Mesh) else face_normals(self.vertices, self.faces)[0]
        v0 = self.vertices[self.faces[:, 0]].astype(np.float64) if self.n_faces else np.zeros((0, 3))
        self.offsets = np.einsum("ij,ij->i", self.normals, v0)  # plane n . X = offset of each face
        if engine == "embree":
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self._scene = rtcore_scene.EmbreeScene()
            if self.n_faces:
                TriangleMesh(self._scene, np.ascontiguousarray(self.vertices), np.ascontiguousarray(self.faces))
        else:
            try:
                import open3d as o3d
            except ImportError:
                raise ImportError("the open3d ray-casting engine needs Open3D: pip install 'meshloc[open3d]' "
                                  "(open3d-cpu)") from None
            self._o3d = o3d
            self._scene = o3d.t.geometry.RaycastingScene()
            if self.n_faces:
                self._scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(self.vertices)),
                                          o3d.core.Tensor(np.ascontiguousarray(self.faces.astype(np.uint32))))

    def _trace(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(t float32 (inf: miss), face id int64 (-1: miss), b1, b2) of float32 rays (N, 3)."""
        if self.engine == "embree":
            res = self._scene.run(o, d, output=1)
            hit = res["primID"] >= 0
            return (np.where(hit, res["tfar"], np.inf), np.where(hit, res["primID"], -1).astype(np.int64),
                    res["u"], res["v"])
        res = self._scene.cast_rays(self._o3d.core.Tensor(np.concatenate([o, d], axis=1)))
        prim = res["primitive_ids"].numpy()
        hit = prim != _O3D_MISS
        uv = res["primitive_uvs"].numpy()
        return (np.where(hit, res["t_hit"].numpy(), np.inf), np.where(hit, prim.astype(np.int64), -1),
                uv[:, 0], uv[:, 1])

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First hit of ``origins + t * directions`` (t > 0), t refined in float64."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        one_origin = len(o) == 1 and len(d) > 1  # a camera: every ray from its centre
        if not one_origin and o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        n = len(d)
        t = np.full(n, np.inf)
        fid = np.full(n, -1, np.int64)
        bary = np.zeros((n, 2))
        if self.n_faces == 0 or n == 0:
            return RayHits(t, fid, bary)
        o32 = np.ascontiguousarray(np.broadcast_to(o, d.shape), np.float32) if one_origin else None
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            oc = o32[s:e] if one_origin else np.ascontiguousarray(o[s:e], np.float32)
            t[s:e], fid[s:e], bary[s:e, 0], bary[s:e, 1] = self._trace(oc, np.ascontiguousarray(d[s:e], np.float32))
        # The engines work in float32; intersect the hit face's plane again in float64.
        h = np.flatnonzero(fid >= 0)
        if len(h):
            f = fid[h]
            n_f = self.normals[f]
            dh = d[h]
            denom = np.einsum("ij,ij->i", n_f, dh)
            ok = np.abs(denom) > 1e-9 * np.sqrt(np.einsum("ij,ij->i", dh, dh))
            n_o = n_f @ o[0] if one_origin else np.einsum("ij,ij->i", n_f, o[h])
            t64 = (self.offsets[f] - n_o) / np.where(ok, denom, 1)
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
