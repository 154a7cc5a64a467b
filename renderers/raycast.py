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

:class:`TiledCaster` traces the union of several casters (the tiles of a streamed scene,
each with its own BVH) as if they were one: a new selection of tiles costs only the BVHs of
the tiles it adds, not one over all of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Sequence

import numpy as np
from renderers.mesh import Mesh, face_normals, index_groups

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
        o, d = _rays(origins, directions)
        n = len(d)
        if self.n_faces == 0 or n == 0:
            return RayHits(np.full(n, np.inf), np.full(n, -1, np.int64), np.zeros((n, 2)))
        t, fid, b1, b2 = self.trace32(o, d)
        bary = np.stack([b1, b2], axis=1).astype(np.float64, copy=False)
        return RayHits(self.refine(t.astype(np.float64), fid, o, d), fid, bary)

    def trace32(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The engine's float32 first hits, unrefined: (t (inf: miss), face id (-1: miss), b1, b2)
        of rays ``d`` (N, 3) from one origin ``o`` (3,) or from origins (N, 3)."""
        n = len(d)
        one_origin = o.ndim == 1
        o32 = o.astype(np.float32) if one_origin else None
        parts = []
        for s in range(0, n, _CHUNK):
            e = min(n, s + _CHUNK)
            oc = o32 if one_origin else np.ascontiguousarray(o[s:e], np.float32)
            parts.append(self._trace(oc, np.ascontiguousarray(d[s:e], np.float32)))
        if len(parts) == 1:
            return parts[0]
        return tuple(np.concatenate(c) for c in zip(*parts))

    def refine(self, t: np.ndarray, fid: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``t`` (float64) of the hits (``fid`` >= 0) intersected with their face's plane again in
        float64 where that agrees with the engine's float32 t; ``o`` (3,) or (N, 3)."""
        # One gather of a (F, 4) row [n, offset] per ray: on a large mesh each gather is a cache
        # miss, and four column gathers would cost four.
        n = len(t)
        h = np.flatnonzero(fid >= 0)
        if not len(h):
            return t
        every = len(h) == n
        f = fid if every else fid[h]
        d = np.asarray(d, np.float64)
        dc = np.ascontiguousarray(d.T if every else d[h].T)
        P = np.ascontiguousarray(np.take(self._planes, f, axis=0).T)  # rows: contiguous arithmetic
        n0, n1, n2 = P[0], P[1], P[2]
        denom = n0 * dc[0] + n1 * dc[1] + n2 * dc[2]
        oc = o if o.ndim == 1 else (o.T if every else o[h].T)
        num = P[3] - (n0 * oc[0] + n1 * oc[1] + n2 * oc[2])
        len2 = dc[0] * dc[0] + dc[1] * dc[1] + dc[2] * dc[2]
        ok = denom * denom > 1e-18 * len2  # |n . d| > 1e-9 |d|: not grazing
        t64 = num / np.where(ok, denom, 1)
        th = t if every else t[h]
        close = ok & (np.abs(t64 - th) <= 1e-4 * th + 1e-4)
        refined = np.where(close, t64, th)
        if every:
            return refined
        t[h] = refined
        return t

    @cached_property
    def _planes(self) -> np.ndarray:
        """(F, 4) float64 rows (normal, offset): the plane n . X = offset of each face."""
        return np.column_stack([self.normals, self.offsets]).astype(np.float64)

    @cached_property
    def bounds(self) -> np.ndarray | None:
        """(2, 3) float64 box of the vertices (None without faces)."""
        if not self.n_faces:
            return None
        return np.stack([self.vertices.min(0), self.vertices.max(0)]).astype(np.float64)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance (N,) float64 metres, inf = miss; face_id (N,) int64, -1 = miss).

        Directions need not be unit: the distance is metric along the ray.
        """
        return _cast(self, origins, directions)


def _rays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    """(origin (3,) when every ray starts there, else origins (N, 3); directions (N, 3)), float64."""
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if len(o) == 1:  # a camera: every ray from its centre
        return o[0], d
    if o.shape != d.shape:
        raise ValueError(f"origins {o.shape} and directions {d.shape} must both be (N, 3)")
    return o, d


def _cast(caster, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    lens = np.linalg.norm(d, axis=1)
    if np.any(lens == 0):
        raise ValueError("ray directions must be non-zero")
    hits = caster.intersect(origins, d / lens[:, None])
    return hits.t, hits.face_id


_BOX_EPS = (1e-4, 1e-6)  # m, and a fraction of the extent: float32 vertices against float64 bounds
_ANGLE_EPS = 1e-5  # rad: azimuth and slope bounds are widened by this (float32 rays), never narrowed


class TiledCaster:
    """First hits against the union of several :class:`RayCaster` s, numbered one after the other.

    Caster k's face i is global face ``offsets[k] + i`` (default: the casters' faces in order,
    the numbering of a :class:`~renderers.mesh.Mesh` of their parts in that order), and the
    hits are the union's: the same face and t as one caster over all the faces (1 ray in 4.6 M
    differed in ``benchmarks/results/tiled_caster.json``, presumably a tie between faces of two
    casters at the same distance: the nearer box's face wins it).

    Rays from one origin (a camera) visit the casters front to back by the distance of their
    boxes, each with only the rays that can reach its box (its azimuth interval and slope
    range seen from the origin, both exact bounds of a box the origin is outside of in xy)
    and have not hit anything nearer than the box. Rays from several origins visit every
    caster.
    """

    def __init__(self, casters: Sequence[RayCaster], offsets: Sequence[int] | None = None) -> None:
        self.casters = list(casters)
        sizes = [c.n_faces for c in self.casters]
        self.offsets = np.asarray(np.cumsum([0] + sizes[:-1]) if offsets is None else offsets, np.int64)
        if len(self.offsets) != len(self.casters):
            raise ValueError(f"{len(self.offsets)} offsets for {len(self.casters)} casters")
        self.n_faces = int(sum(sizes))
        self._live = [k for k, c in enumerate(self.casters) if c.n_faces]
        boxes = np.zeros((len(self.casters), 2, 3))
        for k in self._live:
            b = self.casters[k].bounds
            pad = _BOX_EPS[0] + _BOX_EPS[1] * float(np.max(b[1] - b[0]))
            boxes[k] = b[0] - pad, b[1] + pad
        self.boxes = boxes

    @cached_property
    def normals(self) -> np.ndarray:
        """(F, 3) float64 unit face normals in global face order."""
        out = np.zeros((self.n_faces, 3))
        for k in self._live:
            c = self.casters[k]
            out[self.offsets[k]:self.offsets[k] + c.n_faces] = c.normals
        return out

    def intersect(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """First hit of ``origins + t * directions`` (t > 0) over every caster."""
        o, d = _rays(origins, directions)
        n = len(d)
        t = np.full(n, np.inf, np.float32)  # the engines' float32 t: the union's first hit is their least
        fid, b1, b2 = np.full(n, -1, np.int64), np.zeros(n, np.float32), np.zeros(n, np.float32)
        owner = np.full(n, -1, np.int64)
        if n and self._live:
            if o.ndim == 2:
                for k in self._live:
                    self._merge(k, self.casters[k].trace32(o, d), np.arange(n), t, fid, b1, b2, owner)
            else:
                self._front_to_back(o, d, t, fid, b1, b2, owner)
        t64 = t.astype(np.float64)
        for k, w in index_groups(owner):  # each caster's hits refined with its own planes
            if k < 0:
                continue
            t64[w] = self.casters[k].refine(t64[w], fid[w], o, d[w]) if o.ndim == 1 else \
                self.casters[k].refine(t64[w], fid[w], o[w], d[w])
            fid[w] += self.offsets[k]
        return RayHits(t64, fid, np.stack([b1, b2], axis=1).astype(np.float64))

    def _front_to_back(self, o, d, t, fid, b1, b2, owner) -> None:
        """One origin: the casters by distance, each with the rays that can reach its box. The rays
        are kept in azimuth order, so that a box's rays are slices, not gathers."""
        n = len(d)
        d32 = d.astype(np.float32)  # the bounds are widened by far more than its rounding
        az = np.arctan2(d32[:, 1], d32[:, 0])
        order = np.argsort(az)
        az, d32 = az[order], np.ascontiguousarray(d32[order])
        hxy = np.hypot(d32[:, 0], d32[:, 1])
        reach = np.sqrt(hxy * hxy + d32[:, 2] * d32[:, 2])  # metres per unit of t
        slope = np.divide(d32[:, 2], hxy, out=np.copysign(np.full(n, np.inf, np.float32), d32[:, 2]), where=hxy > 0)
        lo, hi = self.boxes[:, 0], self.boxes[:, 1]
        gap = np.maximum(np.maximum(lo - o, o - hi), 0.0)
        dist = np.sqrt(np.sum(gap * gap, axis=1))  # origin to box (0 inside)
        met = np.full(n, np.inf, np.float32)  # metric distance of the best hit so far
        ts, fs, us, vs, ks = t[order], fid[order], b1[order], b2[order], owner[order]
        for k in sorted(self._live, key=lambda k: dist[k]):
            ranges = self._ranges(o, self.boxes[k], az)
            if ranges is None:
                cand = np.flatnonzero(met > dist[k])
            elif not ranges:
                continue
            else:
                pieces = [s0 + np.flatnonzero((slope[s0:s1] <= smax) & (slope[s0:s1] >= smin) & (met[s0:s1] > dist[k]))
                          for s0, s1, smin, smax in ranges]
                cand = np.concatenate(pieces) if len(pieces) > 1 else pieces[0]
            if not len(cand):
                continue
            better = self._merge(k, self.casters[k].trace32(o, d32[cand]), cand, ts, fs, us, vs, ks)
            met[better] = ts[better] * reach[better]
        t[order], fid[order], b1[order], b2[order], owner[order] = ts, fs, us, vs, ks

    @staticmethod
    def _merge(k, hits, idx: np.ndarray, t, fid, b1, b2, owner) -> np.ndarray:
        """Keep caster k's raw hits of rays ``idx`` where nearer; returns the rays that changed."""
        tk, fk, uk, vk = hits
        better = tk < t[idx]
        where = idx[better]
        t[where], fid[where], b1[where], b2[where] = tk[better], fk[better], uk[better], vk[better]
        owner[where] = k
        return where

    @staticmethod
    def _ranges(o, box, az_sorted) -> list[tuple[int, int, float, float]] | None:
        """The rays that can reach ``box`` from ``o``: (start, stop) slices of the azimuth-sorted
        rays, each with the (least, greatest) slope dz / |dxy| that can; None: every ray (``o``
        is inside the box's xy extent)."""
        lo, hi = box
        rel = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]) - o[:2]
        gap = np.maximum(np.maximum(lo[:2] - o[:2], o[:2] - hi[:2]), 0.0)
        r_min = float(np.hypot(*gap))
        if r_min <= 0:
            return None
        r_max = float(np.max(np.hypot(rel[:, 0], rel[:, 1])))
        # Outside a convex box in xy, the box subtends less than pi around the direction of its centre.
        ref = float(np.arctan2(*(rel.mean(0)[::-1])))
        a = (np.arctan2(rel[:, 1], rel[:, 0]) - ref + np.pi) % (2 * np.pi) - np.pi
        a0, a1 = ref + a.min() - _ANGLE_EPS, ref + a.max() + _ANGLE_EPS
        # A ray of slope s is at height o_z + s r at horizontal distance r in [r_min, r_max].
        top, bottom = hi[2] - o[2], lo[2] - o[2]
        s_max = top / (r_min if top >= 0 else r_max)
        s_min = bottom / (r_min if bottom <= 0 else r_max)
        s_max, s_min = s_max + _ANGLE_EPS * (1 + abs(s_max)), s_min - _ANGLE_EPS * (1 + abs(s_min))  # float32 slopes
        out = []
        for shift in (0.0, 2 * np.pi, -2 * np.pi):
            i0, i1 = np.searchsorted(az_sorted, [a0 + shift, a1 + shift])
            if i1 > i0:
                out.append((int(i0), int(i1), s_min, s_max))
        return out

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`RayCaster.cast`."""
        return _cast(self, origins, directions)
