"""pyrender rasteriser (EGL), with face ids from a second, colour-coded scene.

Two mesh sets are built once: the appearance meshes (texture / vertex / face colours, drawn
with pyrender's unlit FLAT shader) and id meshes whose faces are unwelded and carry their
global id + 1 as an exact 24-bit RGB colour (0 = miss); each pass shows one set. Both are
drawn by one ``OffscreenRenderer`` whose viewport is resized per call (pyrender binds meshes
to the context that drew them first, so one renderer per image size could not share them).

pyrender always draws into a 4x multisample buffer and resolves it with a linear blit,
which would average neighbouring ids at every edge and move depth samples off the pixel
centre; :class:`_SingleSampleRenderer` re-allocates those buffers with one sample.
Depth from pyrender's 24-bit depth buffer is replaced by the exact float64 ray/face-plane
intersection where they agree (``exact_depth=True``, see ``_common.refine_depth``).
"""

from __future__ import annotations

import numpy as np

from renderers import _ensure_headless
from renderers.camera import CameraModel, Rigid
from renderers.mesh import Mesh
from renderers._common import (CV_TO_GL, DEFAULT_NEAR_MIN_M, MAX_FACES_RGB_ID, Raster, RasterRenderer,
                               gl_projection)

_ensure_headless()
import pyrender  # noqa: E402
from OpenGL import GL  # noqa: E402
from pyrender.renderer import Renderer as _PyrenderRenderer  # noqa: E402

_FLAGS = pyrender.RenderFlags.FLAT | pyrender.RenderFlags.SKIP_CULL_FACES


class _SingleSampleRenderer(_PyrenderRenderer):
    """pyrender's Renderer with its multisample buffers given one sample (no antialiasing)."""

    _patched_fb = None

    def _configure_main_framebuffer(self):
        super()._configure_main_framebuffer()
        if self._main_fb_ms is not None and self._patched_fb != self._main_fb_ms:
            w, h = self._main_fb_dims
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_cb_ms)
            GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, 0, GL.GL_RGBA, w, h)
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, self._main_db_ms)
            GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, 0, GL.GL_DEPTH_COMPONENT24, w, h)
            self._patched_fb = self._main_fb_ms


class _Offscreen(pyrender.OffscreenRenderer):
    def _create(self):
        super()._create()
        self._renderer = _SingleSampleRenderer(self.viewport_width, self.viewport_height)

    def delete(self):
        # pyrender's delete() (and its platform's __del__) call eglTerminate on the device's
        # display, which every EGL context of the process shares (other renderers, moderngl):
        # that kills them all. Destroy only our own context.
        from OpenGL import EGL

        plat = self._platform
        if plat is None:
            return
        plat.make_current()
        self._renderer.delete()
        EGL.eglMakeCurrent(plat._egl_display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        EGL.eglDestroyContext(plat._egl_display, plat._egl_context)
        plat._egl_context = None
        plat._egl_display = None  # else the platform's __del__ terminates the display after all
        self._renderer = None
        self._platform = None


class _MatrixCamera(pyrender.Camera):
    """A pyrender camera whose projection is set directly (COLMAP-exact, see gl_projection)."""

    def __init__(self) -> None:
        super().__init__(znear=0.1, zfar=100.0)
        self.P = np.eye(4)

    def get_projection_matrix(self, width=None, height=None):
        return self.P


def encode_ids(ids: np.ndarray) -> np.ndarray:
    """Face ids -> uint8 RGB of id + 1 (little-endian bytes); 0 is the background."""
    v = np.asarray(ids, dtype=np.int64) + 1
    return np.stack([v & 255, (v >> 8) & 255, (v >> 16) & 255], axis=-1).astype(np.uint8)


def decode_ids(rgb: np.ndarray) -> np.ndarray:
    c = rgb.astype(np.int64)
    return (c[..., 0] | (c[..., 1] << 8) | (c[..., 2] << 16)).astype(np.int32) - 1


def _material(**kw) -> "pyrender.MetallicRoughnessMaterial":
    return pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], doubleSided=True, **kw)


class PyrenderRenderer(RasterRenderer):
    """pyrender (OpenGL 3.3 through PyOpenGL) rasteriser."""

    name = "pyrender"

    def __init__(self, scene: Mesh, lighting: str = "albedo", near_min: float = DEFAULT_NEAR_MIN_M,
                 cube_scale: float = 1.0, exact_depth: bool = True) -> None:
        super().__init__(scene, lighting, near_min=near_min, cube_scale=cube_scale)
        if scene.n_faces > MAX_FACES_RGB_ID:
            raise ValueError(f"pyrender backend encodes face ids in 24 bits: {scene.n_faces} faces "
                             f"exceed {MAX_FACES_RGB_ID}; use the moderngl or embree backend")
        self.exact_depth = bool(exact_depth)
        self._camera = _MatrixCamera()
        # One pyrender scene holds both mesh sets and each pass hides the other set: pyrender
        # evicts from the GPU every mesh that is not in the scene being drawn, so two scenes
        # would re-upload all geometry and textures on every pass.
        self._scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[1, 1, 1])
        self._colour_meshes, self._id_meshes = [], []
        for part in scene.parts:
            if part.n_faces:
                self._colour_meshes.append(pyrender.Mesh([self._colour_primitive(part)]))
                self._id_meshes.append(pyrender.Mesh([self._id_primitive(part)]))
        for m in self._colour_meshes + self._id_meshes:
            self._scene.add(m)
        self._cam_node = self._scene.add(self._camera)
        self._offscreen = _Offscreen(64, 64)  # the EGL context is made here, in this process

    @staticmethod
    def _colour_primitive(part) -> "pyrender.Primitive":
        kind = part.appearance
        if kind == "texture":
            img = np.ascontiguousarray(np.asarray(part.texture)[..., :3])
            tex = pyrender.Texture(source=img, source_channels="RGB")
            return pyrender.Primitive(positions=part.vertices, indices=part.faces, texcoord_0=part.uv,
                                      material=_material(baseColorTexture=tex))
        if kind == "face":  # a colour per face needs its own three vertices
            pos = part.vertices[part.faces].reshape(-1, 3)
            col = np.repeat(np.asarray(part.face_colors[:, :3], np.uint8), 3, axis=0)
            return pyrender.Primitive(positions=pos, color_0=col, material=_material())
        return pyrender.Primitive(positions=part.vertices, indices=part.faces, color_0=part.vertex_rgb(),
                                  material=_material())

    @staticmethod
    def _id_primitive(part) -> "pyrender.Primitive":
        pos = part.vertices[part.faces].reshape(-1, 3)
        col = np.repeat(encode_ids(part.face_offset + np.arange(part.n_faces)), 3, axis=0)
        return pyrender.Primitive(positions=pos, color_0=col, material=_material())

    def _raster(self, camera: CameraModel, pose: Rigid, near: float, far: float) -> Raster:
        if self._offscreen is None:
            raise RuntimeError("this pyrender renderer is closed")
        self._camera.P = gl_projection(camera, near, far)
        self._camera.znear, self._camera.zfar = near, far
        self._scene.set_pose(self._cam_node, pose.inverse_matrix() @ CV_TO_GL)  # camera -> world, GL axes
        self._offscreen.viewport_width, self._offscreen.viewport_height = camera.width, camera.height
        self._show(colour=True)
        rgb, _ = self._offscreen.render(self._scene, flags=_FLAGS)
        self._show(colour=False)
        ids, depth = self._offscreen.render(self._scene, flags=_FLAGS)
        fid = decode_ids(ids)
        return Raster(np.ascontiguousarray(rgb), np.where(fid >= 0, depth, 0).astype(np.float32), fid)

    def _show(self, colour: bool) -> None:
        for m in self._colour_meshes:
            m.is_visible = colour
        for m in self._id_meshes:
            m.is_visible = not colour

    def close(self) -> None:
        if self._offscreen is not None:
            self._offscreen.delete()
            self._offscreen = None
