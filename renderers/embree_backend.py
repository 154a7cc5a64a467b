"""Embree ray casting: the exact reference backend, and a reusable :class:`RayCaster`.

One ray per pixel centre, for every camera model (distorted models trace their exact
rays, EQUIRECTANGULAR its unit rays), so nothing is resampled. Colours come from the hit's
barycentric coordinates: texture bilinear at the interpolated uv (OpenGL convention,
v up, repeat wrap, no mipmaps), interpolated vertex colours, or the face colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from meshloc.camera import Camera
from meshloc.pose import Pose
from meshloc.scene import MeshScene
from renderers._common import FaceTable, SmallCache, appearance, empty_result, finish, world_dirs
from renderers.base import Renderer, RenderResult

_CHUNK = 1 << 20  # rays per embree call (bounds the float32 copies)


@dataclass(frozen=True)
class RayHits:
    """First hits of a batch of rays."""

    t: np.ndarray  # (N,) float64 ray parameter (in units of the direction's length), inf = miss
    face_id: np.ndarray  # (N,) int64 global face id, -1 = miss
    bary: np.ndarray  # (N, 2) float64 (b1, b2): hit = (1-b1-b2) v0 + b1 v1 + b2 v2


class RayCaster:
    """First-hit ray casting against a whole :class:`MeshScene` (BVH built once, here)."""

    def __init__(self, scene: MeshScene) -> None:
        verts, faces = scene.merged
        self.n_faces = len(faces)
        self._table = FaceTable(scene)
        self._scene = rtcore_scene.EmbreeScene()
        if self.n_faces:
            TriangleMesh(self._scene, np.ascontiguousarray(verts, np.float32), np.ascontiguousarray(faces, np.int32))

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
            n_f = self._table.normals[fid[h]]
            denom = np.einsum("ij,ij->i", n_f, d[h])
            ok = np.abs(denom) > 1e-9 * np.linalg.norm(d[h], axis=1)
            t64 = (self._table.offsets[fid[h]] - np.einsum("ij,ij->i", n_f, o[h])) / np.where(ok, denom, 1)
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


def _sample_bilinear(tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Texture (H, W, 3) uint8 at OpenGL uv (v up, texel centres at (k + 0.5) / size, repeat).

    cv2.remap does the bilinear lookup (1/32 texel sub-steps, like GPU samplers); its maps
    must stay under 32767 rows and columns, so the samples are laid out 1024 to a row.
    """
    import cv2

    H, W = tex.shape[:2]
    n = len(uv)
    rows = -(-n // 1024)
    mx = np.zeros(rows * 1024, np.float32)
    my = np.zeros(rows * 1024, np.float32)
    mx[:n] = uv[:, 0] * W - 0.5
    my[:n] = (1.0 - uv[:, 1]) * H - 0.5  # image row 0 is v = 1
    out = np.empty((rows * 1024, 3), np.uint8)
    for r0 in range(0, rows, 32000):
        sl = slice(r0 * 1024, min(rows, r0 + 32000) * 1024)
        out[sl] = cv2.remap(tex, mx[sl].reshape(-1, 1024), my[sl].reshape(-1, 1024), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_WRAP).reshape(-1, 3)
    return out[:n]


class EmbreeRenderer(Renderer):
    """Renderer by ray casting every pixel centre with Embree (CPU)."""

    name = "embree"

    def __init__(self, scene: MeshScene, lighting: str = "albedo") -> None:
        super().__init__(scene, lighting)
        self.caster = RayCaster(scene)
        self.table = self.caster._table
        self._rays = SmallCache(8)
        self._offsets = np.array([p.face_offset for p in scene.parts] + [scene.n_faces], np.int64)
        self._textures = {k: np.ascontiguousarray(np.asarray(p.texture)[..., :3], np.uint8)
                          for k, p in enumerate(scene.parts) if appearance(p) == "texture"}

    def _colours(self, fid: np.ndarray, bary: np.ndarray) -> np.ndarray:
        rgb = np.zeros((len(fid), 3), np.uint8)
        part_of = np.searchsorted(self._offsets, fid, side="right") - 1
        for k, part in enumerate(self.scene.parts):
            sel = np.nonzero(part_of == k)[0]
            if len(sel) == 0:
                continue
            local = fid[sel] - part.face_offset
            kind = appearance(part)
            if kind == "face":
                rgb[sel] = part.face_colors[local, :3]
                continue
            tri = part.faces[local]
            w = np.stack([1 - bary[sel, 0] - bary[sel, 1], bary[sel, 0], bary[sel, 1]], axis=1)
            if kind == "texture":
                uv = np.einsum("nk,nkc->nc", w, part.uv[tri].astype(np.float64))
                rgb[sel] = _sample_bilinear(self._textures[k], uv)
            else:  # vertex colours, or the grey fallback
                col = part.vertex_rgb()[tri].astype(np.float64)
                rgb[sel] = np.clip(np.rint(np.einsum("nk,nkc->nc", w, col)), 0, 255).astype(np.uint8)
        return rgb

    def _render(self, camera: Camera, pose: Pose) -> RenderResult:
        if self.caster.n_faces == 0:
            return empty_result(camera, self.scene.has_labels)
        rays = self._rays.get_or_make(camera, camera.rays)  # z = 1 (pinhole) or unit (panorama)
        if camera.is_panorama:
            rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        H, W = camera.height, camera.width
        dirs = world_dirs(rays, pose)
        hits = self.caster.intersect(pose.center[None], dirs.reshape(-1, 3))
        fid = hits.face_id
        m = fid >= 0
        rgb = np.zeros((H * W, 3), np.uint8)
        rgb[m] = self._colours(fid[m], hits.bary[m])
        depth = np.where(m, hits.t, 0.0)  # t along z = 1 rays is z-depth; along unit rays, distance
        return finish(self.table, self.lighting, rgb.reshape(H, W, 3), depth.reshape(H, W),
                      fid.reshape(H, W), lambda: dirs)
