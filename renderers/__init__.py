"""Rendering backends behind one interface (see :mod:`renderers.base`).

>>> r = renderers.create("embree", scene)   # or "pyrender", "moderngl"
>>> out = r.render(camera, pose)            # RenderResult: rgb, depth, mask, face_id, label
"""

from __future__ import annotations

import importlib
import os

from renderers.base import LIGHTING_MODES, Renderer, RenderResult

# name -> "module:Class"; imported lazily so that a missing GL stack only breaks its backend.
BACKENDS: dict[str, str] = {
    "pyrender": "renderers.pyrender_backend:PyrenderRenderer",
    "moderngl": "renderers.moderngl_backend:ModernGLRenderer",
    "embree": "renderers.embree_backend:EmbreeRenderer",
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


def create(name: str, scene, **kwargs) -> Renderer:
    """Build a renderer for ``scene``; heavy state (context, BVH) is made here, once."""
    return backend_class(name)(scene, **kwargs)


__all__ = ["BACKENDS", "LIGHTING_MODES", "Renderer", "RenderResult", "backend_class", "create"]
