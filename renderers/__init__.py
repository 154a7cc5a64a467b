"""Rendering backends behind one interface, and Embree ray casting as a service of its own.

Stands alone: imports nothing from meshloc. A renderer takes a camera (COLMAP model, size,
parameters: :class:`~renderers.camera.CameraModel`), a world -> camera transform (anything
with ``R`` and ``t``, or a 4x4 matrix) and mesh arrays (:class:`~renderers.mesh.Mesh`).

>>> r = renderers.create("embree", mesh)    # or "pyrender", "moderngl"
>>> out = r.render(camera, pose)            # RenderResult: rgb, depth, mask, face_id, label
>>> hits = renderers.RayCaster(mesh).intersect(origins, directions)
"""

from __future__ import annotations

import importlib
import os

from renderers.base import LIGHTING_MODES, Renderer, RenderResult
from renderers.cache import LRUCache
from renderers.camera import CameraModel, Rigid
from renderers.mesh import Mesh, MeshPart, face_normals

# name -> "module:Class"; imported lazily so that a missing GL stack only breaks its backend.
BACKENDS: dict[str, str] = {
    "pyrender": "renderers.pyrender_backend:PyrenderRenderer",
    "moderngl": "renderers.moderngl_backend:ModernGLRenderer",
    "embree": "renderers.embree_backend:EmbreeRenderer",
    "open3d": "renderers.embree_backend:Open3DRenderer",  # needs the optional open3d package
}


def _ensure_headless() -> None:
    # GL backends need a headless platform; EGL with Mesa works without a display.
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def backend_class(name: str) -> type[Renderer]:
    if name not in BACKENDS:
        raise ValueError(f"unknown renderer {name!r}; expected one of {', '.join(BACKENDS)}")
    _ensure_headless()
    mod, cls = BACKENDS[name].split(":")
    return getattr(importlib.import_module(mod), cls)


def create(name: str, mesh: Mesh, **kwargs) -> Renderer:
    """Build a renderer for ``mesh``; heavy state (context, BVH) is made here, once."""
    return backend_class(name)(mesh, **kwargs)


def __getattr__(name: str):
    # RayCaster needs embreex; import it only when asked for.
    if name == "RayCaster":
        from renderers.raycast import RayCaster

        return RayCaster
    raise AttributeError(name)


__all__ = ["BACKENDS", "LIGHTING_MODES", "LRUCache", "CameraModel", "Mesh", "MeshPart", "RayCaster", "Renderer",
           "RenderResult", "Rigid", "backend_class", "create", "face_normals"]
