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
from renderers.mesh import Mesh, index_groups
from renderers.raycast import RayCaster


class EmbreeRenderer(Renderer):
    """Renderer by ray casting every pixel centre (CPU), with Embree."""

    name = "embree"
    engine = "embree"

    def __init__(self, scene: Mesh, lighting: str = "albedo", caster=None) -> None:
        """``caster``: one already built over ``scene``'s faces in its order (a
        :class:`~renderers.raycast.TiledCaster` of streamed tiles), instead of a new BVH."""
        super().__init__(scene, lighting)
        if caster is not None and caster.n_faces != scene.n_faces:
            raise ValueError(f"the caster holds {caster.n_faces} faces, the scene {scene.n_faces}")
        self.caster = caster if caster is not None else RayCaster(scene, engine=self.engine)
        self.table = FaceTable(scene)
        self._rays = LRUCache(8)
        self._offsets = np.array([p.face_offset for p in scene.parts] + [scene.n_faces], np.int64)

    def _colours(self, fid: np.ndarray, bary: np.ndarray) -> np.ndarray:
        b1, b2 = bary[:, 0], bary[:, 1]
        w0 = 1 - b1 - b2
        parts = self.scene.parts
        if len(parts) == 1:  # the common case: no search for which part each face is in
            return parts[0].colour_at_weights(fid, w0, b1, b2)
        rgb = np.zeros((len(fid), 3), np.uint8)
        # the pixels grouped by part: a city tile selection holds hundreds of parts
        for k, sel in index_groups(np.searchsorted(self._offsets, fid, side="right") - 1):
            part = parts[k]
            rgb[sel] = part.colour_at_weights(fid[sel] - part.face_offset, w0[sel], b1[sel], b2[sel])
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
        # Colour every pixel, misses as face 0, rather than gather the hits and scatter them
        # back: cheaper when most rays hit; finish() zeroes the misses.
        rgb = self._colours(np.where(m, fid, 0), hits.bary)
        depth = np.where(m, hits.t, 0.0)  # t along z = 1 rays is z-depth; along unit rays, distance
        return finish(self.table, self.lighting, rgb.reshape(H, W, 3), depth.reshape(H, W),
                      fid.reshape(H, W), lambda: dirs)


class Open3DRenderer(EmbreeRenderer):
    """The same renderer with Open3D's ``RaycastingScene`` tracing the rays (packets, every core)."""

    name = "open3d"
    engine = "open3d"
