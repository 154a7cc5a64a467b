"""ModernGL rasteriser on a headless EGL context, with its own GLSL shaders.

One pass writes three targets: albedo (RGBA8), global face id (R32I, from
``gl_PrimitiveID`` + the part's face offset) and the linear z-depth (R32F, interpolated
view-space z, so no depth-buffer precision is lost; 0 = miss). Geometry and textures
are uploaded once in ``__init__``; framebuffers are cached per image size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from renderers import _ensure_headless
from renderers.cache import LRUCache
from renderers.camera import CameraModel, Rigid
from renderers.mesh import Mesh
from renderers._common import DEFAULT_NEAR_MIN_M, Raster, RasterRenderer, gl_projection, gl_view

_ensure_headless()
import moderngl  # noqa: E402

_FACE_TEX_WIDTH = 4096  # face colours live in a 2D texture, fetched by gl_PrimitiveID

_VERT = """
#version 330
uniform mat4 mvp;
uniform vec4 zrow;  // OpenCV z-depth = dot(zrow, (p, 1)), computed per vertex, interpolated
in vec3 in_pos;
#if MODE == 0
in vec2 in_uv;
out vec2 v_uv;
#elif MODE == 1
in vec3 in_col;
out vec3 v_col;
#endif
out float v_z;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_z = dot(zrow, vec4(in_pos, 1.0));
#if MODE == 0
    v_uv = in_uv;
#elif MODE == 1
    v_col = in_col;
#endif
}
"""

_FRAG = """
#version 330
uniform int face_offset;
#if MODE == 0
uniform sampler2D tex;
in vec2 v_uv;
#elif MODE == 1
in vec3 v_col;
#elif MODE == 2
uniform sampler2D face_tex;
#endif
in float v_z;
layout(location = 0) out vec4 out_rgb;
layout(location = 1) out int out_id;
layout(location = 2) out float out_z;
void main() {
#if MODE == 0
    out_rgb = vec4(texture(tex, v_uv).rgb, 1.0);
#elif MODE == 1
    out_rgb = vec4(v_col, 1.0);
#else
    int p = gl_PrimitiveID;
    out_rgb = vec4(texelFetch(face_tex, ivec2(p % FACE_TEX_WIDTH, p / FACE_TEX_WIDTH), 0).rgb, 1.0);
#endif
    out_id = gl_PrimitiveID + face_offset;
    out_z = v_z;
}
"""

_MODES = {"texture": 0, "vertex": 1, "none": 1, "face": 2}


def _source(src: str, mode: int) -> str:
    head, rest = src.split("\n", 2)[1], src.split("\n", 2)[2]
    return f"{head}\n#define MODE {mode}\n#define FACE_TEX_WIDTH {_FACE_TEX_WIDTH}\n{rest}"


@dataclass(eq=False)
class _GLPart:
    vao: "moderngl.VertexArray"
    mode: int
    face_offset: int
    texture: "moderngl.Texture | None"
    buffers: list


class ModernGLRenderer(RasterRenderer):
    """OpenGL 3.3 rasteriser through moderngl; pinhole, distorted (remapped) and panoramas."""

    name = "moderngl"

    def __init__(self, scene: Mesh, lighting: str = "albedo", near_min: float = DEFAULT_NEAR_MIN_M,
                 cube_scale: float = 1.0, mipmaps: bool = True) -> None:
        super().__init__(scene, lighting, near_min=near_min, cube_scale=cube_scale)
        self.ctx = moderngl.create_standalone_context(backend="egl", require=330)
        self._closed = False
        self._fbos = LRUCache(4, on_evict=lambda objs: [o.release() for o in objs])
        with self.ctx:
            self._programs = {m: self.ctx.program(vertex_shader=_source(_VERT, m), fragment_shader=_source(_FRAG, m))
                              for m in (0, 1, 2)}
            self._parts = [self._upload(p, mipmaps) for p in scene.parts if p.n_faces]

    def _upload(self, part, mipmaps: bool) -> _GLPart:
        ctx = self.ctx
        kind = part.appearance
        mode = _MODES[kind]
        prog = self._programs[mode]
        pos = ctx.buffer(np.ascontiguousarray(part.vertices, np.float32).tobytes())
        ibo = ctx.buffer(np.ascontiguousarray(part.faces, np.uint32).tobytes())
        content = [(pos, "3f", "in_pos")]
        buffers = [pos, ibo]
        tex = None
        if kind == "texture":
            uvb = ctx.buffer(np.ascontiguousarray(part.uv, np.float32).tobytes())
            content.append((uvb, "2f", "in_uv"))
            buffers.append(uvb)
            img = np.ascontiguousarray(np.flipud(np.asarray(part.texture)[..., :3]), np.uint8)  # GL row 0 = v 0
            tex = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes(), alignment=1)
            if mipmaps:
                tex.build_mipmaps()
                tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            else:
                tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        elif mode == 1:
            col = ctx.buffer((part.vertex_rgb().astype(np.float32) / 255).tobytes())
            content.append((col, "3f", "in_col"))
            buffers.append(col)
        else:
            F = part.n_faces
            rows = -(-F // _FACE_TEX_WIDTH)
            data = np.zeros((rows * _FACE_TEX_WIDTH, 3), np.uint8)
            data[:F] = part.face_colors[:, :3]
            tex = ctx.texture((_FACE_TEX_WIDTH, rows), 3, data.tobytes(), alignment=1)
            tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
        vao = ctx.vertex_array(prog, content, index_buffer=ibo, index_element_size=4)
        return _GLPart(vao, mode, part.face_offset, tex, buffers)

    def _fbo(self, W: int, H: int):
        def make():
            ctx = self.ctx
            rb = [ctx.renderbuffer((W, H), 4), ctx.renderbuffer((W, H), 1, dtype="i4"),
                  ctx.renderbuffer((W, H), 1, dtype="f4")]
            depth = ctx.depth_renderbuffer((W, H))
            fbo = ctx.framebuffer(color_attachments=rb, depth_attachment=depth)
            return fbo, *rb, depth

        return self._fbos.get_or_make((W, H), make)[0]

    def _raster(self, camera: CameraModel, pose: Rigid, near: float, far: float) -> Raster:
        if self._closed:
            raise RuntimeError("this moderngl renderer is closed")
        W, H = camera.width, camera.height
        mvp = gl_projection(camera, near, far) @ gl_view(pose)
        zrow = np.append(pose.R[2], pose.t[2])
        with self.ctx:
            fbo = self._fbo(W, H)
            fbo.use()
            self.ctx.enable(moderngl.DEPTH_TEST)
            self.ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            for gp in self._parts:
                prog = self._programs[gp.mode]
                prog["mvp"].write(mvp.T.astype(np.float32).tobytes())  # GL matrices are column-major
                prog["zrow"].value = tuple(float(x) for x in zrow)
                prog["face_offset"].value = gp.face_offset
                if gp.texture is not None:
                    gp.texture.use(0)
                    prog["tex" if gp.mode == 0 else "face_tex"].value = 0
                gp.vao.render(moderngl.TRIANGLES)
            rgb = np.frombuffer(fbo.read(components=3, attachment=0, alignment=1), np.uint8).reshape(H, W, 3)
            fid = np.frombuffer(fbo.read(components=1, attachment=1, dtype="i4", alignment=1), np.int32).reshape(H, W)
            z = np.frombuffer(fbo.read(components=1, attachment=2, dtype="f4", alignment=1), np.float32).reshape(H, W)
        # GL rows start at the bottom of the image. Misses are read from the float z target
        # (cleared to 0, every fragment has z >= near > 0): clearing an integer target with
        # a float colour, as Framebuffer.clear does, is undefined in GL.
        z = z[::-1]
        return Raster(rgb[::-1].copy(), np.where(z > 0, z, 0).astype(np.float32), np.where(z > 0, fid[::-1], -1))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self.ctx:
            for objs in self._fbos.values():
                for o in objs:
                    o.release()
            self._fbos.clear()
            for gp in self._parts:
                gp.vao.release()
                for b in gp.buffers:
                    b.release()
                if gp.texture is not None:
                    gp.texture.release()
            for p in self._programs.values():
                p.release()
        self.ctx.release()
