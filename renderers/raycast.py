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
from functools import cached_property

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
        """(t float32 (inf: miss), face id int64 (-1: miss), b1, b2) of float32 rays: directions
        ``d`` (N, 3) from origins ``o`` (N, 3), or from one origin ``o`` (3,)."""
        if self.engine == "embree":
            if o.ndim == 1:
                o = np.ascontiguousarray(np.broadcast_to(o, d.shape))
            res = self._scene.run(o, d, output=1)
            prim = res["primID"]
            hit = prim >= 0
            return np.where(hit, res["tfar"], np.inf), prim.astype(np.int64), res["u"], res["v"]
        rays = np.empty((len(d), 6), np.float32)  # one packet array, filled in place: no concatenate
        rays[:, :3] = o
        rays[:, 3:] = d
        res = self._scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        prim = res["primitive_ids"].numpy()
        fid = prim.astype(np.int64)
        fid[prim == _O3D_MISS] = -1
        uv = res["primitive_uvs"].numpy()
        return res["t_hit"].numpy(), fid, uv[:, 0], uv[:, 1]  # t_hit is inf for a miss already

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First hit of ``origins + t * directions`` (t > 0), t refined in float64."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        one_origin = len(o) == 1 and len(d) > 1  # a camera: every ray from its centre
        if not one_origin and o.shape != d.shape:
            raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
        n = len(d)
        if self.n_faces == 0 or n == 0:
            return RayHits(np.full(n, np.inf), np.full(n, -1, np.int64), np.zeros((n, 2)))
        o32 = o[0].astype(np.float32) if one_origin else None
        parts = []
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            oc = o32 if one_origin else np.ascontiguousarray(o[s:e], np.float32)
            parts.append(self._trace(oc, np.ascontiguousarray(d[s:e], np.float32)))
        t, fid, b1, b2 = (np.concatenate(c) if len(parts) > 1 else c[0] for c in zip(*parts))
        t = t.astype(np.float64)
        bary = np.stack([b1, b2], axis=1).astype(np.float64, copy=False)
        # The engines work in float32; intersect the hit face's plane again in float64. One
        # gather of a (F, 4) row [n, offset] per ray: on a large mesh each gather is a cache
        # miss, and four column gathers would cost four.
        h = np.flatnonzero(fid >= 0)
        if len(h):
            every = len(h) == n
            f = fid if every else fid[h]
            dc = np.ascontiguousarray(d.T if every else d[h].T)
            P = np.ascontiguousarray(np.take(self._planes, f, axis=0).T)  # rows: contiguous arithmetic
            n0, n1, n2 = P[0], P[1], P[2]
            denom = n0 * dc[0] + n1 * dc[1] + n2 * dc[2]
            oc = o[0] if one_origin else (o.T if every else o[h].T)
            num = P[3] - (n0 * oc[0] + n1 * oc[1] + n2 * oc[2])
            len2 = dc[0] * dc[0] + dc[1] * dc[1] + dc[2] * dc[2]
            ok = denom * denom > 1e-18 * len2  # |n . d| > 1e-9 |d|: not grazing
            t64 = num / np.where(ok, denom, 1)
            th = t if every else t[h]
            close = ok & (np.abs(t64 - th) <= 1e-4 * th + 1e-4)
            refined = np.where(close, t64, th)
            if every:
                t = refined
            else:
                t[h] = refined
        return RayHits(t, fid, bary)

    @cached_property
    def _planes(self) -> np.ndarray:
        """(F, 4) float64 rows (normal, offset): the plane n . X = offset of each face."""
        return np.column_stack([self.normals, self.offsets]).astype(np.float64)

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
