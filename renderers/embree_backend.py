"""Ray-casting renderers: ``embree`` (the exact reference backend) and ``open3d`` (the same
renderer on Open3D's ray caster).

One ray per pixel centre, for every camera model (distorted models trace their exact
rays, EQUIRECTANGULAR its unit rays), so nothing is resampled. Colours come from the hit's
barycentric coordinates (:meth:`~renderers.mesh.MeshPart.colour_at`): texture bilinear at
the interpolated uv (OpenGL convention, v up, repeat wrap, no mipmaps), interpolated vertex
colours, or the face colour. The ray casting itself is :class:`renderers.raycast.RayCaster`.
"""

from __future__ import annotations

import numpy as np

from renderers._common import FaceTable, empty_result, finish, world_dirs
from renderers.base import Renderer, RenderResult
from renderers.cache import LRUCache
from renderers.camera import CameraModel, Rigid
from renderers.mesh import Mesh
from renderers.raycast import RayCaster


class EmbreeRenderer(Renderer):
    """Renderer by ray casting every pixel centre (CPU), with Embree."""

    name = "embree"
    engine = "embree"

    def __init__(self, scene: Mesh, lighting: str = "albedo") -> None:
        super().__init__(scene, lighting)
        self.caster = RayCaster(scene, engine=self.engine)
        self.table = FaceTable(scene)
        self._rays = LRUCache(8)
        self._offsets = np.array([p.face_offset for p in scene.parts] + [scene.n_faces], np.int64)

    def _colours(self, fid: np.ndarray, bary: np.ndarray) -> np.ndarray:
        rgb = np.zeros((len(fid), 3), np.uint8)
        part_of = np.searchsorted(self._offsets, fid, side="right") - 1
        for k, part in enumerate(self.scene.parts):
            sel = np.nonzero(part_of == k)[0]
            if len(sel):
                w = np.stack([1 - bary[sel, 0] - bary[sel, 1], bary[sel, 0], bary[sel, 1]], axis=1)
                rgb[sel] = part.colour_at(fid[sel] - part.face_offset, w)
        return rgb

    def _render(self, camera: CameraModel, pose: Rigid) -> RenderResult:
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


class Open3DRenderer(EmbreeRenderer):
    """The same renderer with Open3D's ``RaycastingScene`` tracing the rays (packets, every core)."""

    name = "open3d"
    engine = "open3d"
