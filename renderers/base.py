"""The renderer interface shared by every backend.

A renderer is built once per :class:`~renderers.mesh.Mesh` (GL context, GPU buffers or
BVH made in ``__init__``) and then renders many (camera, pose) pairs. Construct renderers
inside the process that uses them (e.g. in a Dask worker), never pickle one.

Outputs (:class:`RenderResult`), for a camera of size W x H:

- ``rgb``: (H, W, 3) uint8. ``lighting="albedo"`` (default) shows the unlit texture or vertex
  colour; ``"lit"`` adds a simple headlight Lambert term.
- ``depth``: (H, W) float32 metres: z-depth along the optical axis for pinhole cameras, ray
  distance from the centre for EQUIRECTANGULAR. 0 where nothing was hit.
- ``mask``: (H, W) bool, True where a surface was hit.
- ``face_id``: (H, W) int32 global face id (see Mesh), -1 where missed.
- ``label``: (H, W) int32 semantic label per pixel when the scene has labels, else None.

Pixel (row i, col j) samples the ray through the pixel centre (j + 0.5, i + 0.5) (COLMAP).
"""

from __future__ import annotations

import abc
import time
from dataclasses import dataclass

import numpy as np

from renderers.camera import CameraModel, Rigid
from renderers.mesh import Mesh

LIGHTING_MODES = ("albedo", "lit")


@dataclass(eq=False)
class RenderResult:
    rgb: np.ndarray
    depth: np.ndarray
    mask: np.ndarray
    face_id: np.ndarray
    label: np.ndarray | None
    seconds: float = 0.0

    def points_world(self, camera, pose) -> np.ndarray:
        """(H, W, 3) world point per pixel (NaN where missed), from depth and the camera rays."""
        camera, pose = CameraModel.of(camera), Rigid.of(pose)
        rays = camera.rays()
        if camera.is_panorama:
            rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
        pc = rays * self.depth[..., None]
        pw = (pc.reshape(-1, 3) - pose.t) @ pose.R  # R^T (X_cam - t)
        pw = pw.reshape(pc.shape)
        pw[~self.mask] = np.nan
        return pw


class Renderer(abc.ABC):
    """Base class: subclasses implement :meth:`_render` for undistorted cameras."""

    name: str = "base"

    def __init__(self, scene: Mesh, lighting: str = "albedo") -> None:
        if lighting not in LIGHTING_MODES:
            raise ValueError(f"unknown lighting {lighting!r}; expected one of {LIGHTING_MODES}")
        self.scene = scene
        self.lighting = lighting

    def render(self, camera, pose) -> RenderResult:
        """Render ``camera`` (a :class:`CameraModel` or anything with model, width, height and
        params) at ``pose`` (world -> camera: an object with R and t, or a 4x4 matrix)."""
        t0 = time.perf_counter()
        res = self._render(CameraModel.of(camera), Rigid.of(pose))
        res.seconds = time.perf_counter() - t0
        return res

    @abc.abstractmethod
    def _render(self, camera: CameraModel, pose: Rigid) -> RenderResult:
        ...

    def close(self) -> None:
        """Release GL contexts / buffers. Safe to call twice."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
