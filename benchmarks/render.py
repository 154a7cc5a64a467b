"""Render speed of every backend on the same textured terrain, at several mesh sizes, against
a bare draw / trace loop of the same library and Open3D's RaycastingScene as an outside peer.

    python benchmarks/render.py            # 1e4, 1e5, 1e6, 2.5e6 triangles + the Toufeng mesh; 640x480, 1280x960
    python benchmarks/render.py --quick    # 1e4, 1e5 triangles at 640x480

Writes benchmarks/results/render.json ({"meta": load averages..., "rows": [...]}: one row per
backend x mesh x size: backend, mesh, triangles, width, height, renders_per_s, build_s,
bare_per_s, ratio_to_bare, ratio_to_open3d) and prints a Markdown table.

``build_s`` is the time to the first image: constructor (GL context, uploads, BVH) plus the
first render, which is where pyrender uploads its meshes. ``renders_per_s`` counts the
renders after it (RGB + depth + face ids + mask, albedo, pinhole). The *bare loop* is the
least the library does for the same image, timed in the same run on the same mesh and poses:
embree and open3d cast the same rays and return (t, primitive id, barycentrics); moderngl
draws the same buffers with a constant-colour shader and reads back one colour buffer;
pyrender renders its scene once (colour + depth) with its own flags. ``ratio_to_bare`` =
bare rate / backend rate (1.0: nothing lost over the library); ``ratio_to_open3d`` = Open3D
RaycastingScene rate / backend rate (depth + ids only, as the issue measured it).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import renderers  # noqa: E402
from renderers.camera import CameraModel, Rigid  # noqa: E402
from meshloc.geometry.camera import Camera  # noqa: E402
from meshloc.util.files import write_json_atomic  # noqa: E402
from meshloc.geometry.pose import Pose  # noqa: E402
from meshloc.geometry.scene import MeshPart, MeshScene  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "render.json"
TERRAIN_M = 400.0  # terrain side in metres


def terrain(n_triangles: int, seed: int = 0) -> MeshScene:
    """A noisy, textured height-field grid with about ``n_triangles`` faces."""
    n = max(2, int(round(np.sqrt(n_triangles / 2))))  # n x n cells, 2 triangles each
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, n + 1)
    X, Y = np.meshgrid(s * TERRAIN_M - TERRAIN_M / 2, s * TERRAIN_M - TERRAIN_M / 2)
    Z = 15 * np.sin(X / 37) * np.cos(Y / 53) + 4 * np.sin(X / 7.3 + Y / 5.1) + rng.normal(0, 0.3, X.shape)
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    uv = np.stack([np.tile(s, n + 1), np.repeat(s, n + 1)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    F = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    tex = (rng.random((1024, 1024, 3)) * 255).astype(np.uint8)
    return MeshScene([MeshPart("terrain", V, F, uv=uv, texture=tex)])


def poses(scene: MeshScene) -> list[Pose]:
    """Oblique views from 60 m above the ground, the image filled with it: over the middle of the
    mesh's box, 60 m above its median height (the Toufeng mesh lies 40-430 m from the origin:
    views over the origin, as before, missed it)."""
    v = scene.merged[0]
    c = np.array([*(v[:, :2].min(0) + v[:, :2].max(0)) / 2, np.median(v[:, 2])])
    return [Pose.from_yaw_pitch(c + [0, -20, 60], yaw, -35) for yaw in (0, 10, 20, 30)]


def time_backend(name: str, scene: MeshScene, camera: Camera, min_renders: int,
                 min_seconds: float) -> tuple[float, float]:
    ps = poses(scene)
    t0 = time.perf_counter()
    r = renderers.create(name, scene)
    r.render(camera, ps[0])
    build = time.perf_counter() - t0
    n, t1 = 0, time.perf_counter()
    while n < min_renders or time.perf_counter() - t1 < min_seconds:
        r.render(camera, ps[n % len(ps)])
        n += 1
    rate = n / (time.perf_counter() - t1)
    r.close()
    return rate, build


def _loop(once, ps, min_renders: int, min_seconds: float) -> float:
    once(ps[0])  # warm: first-use allocations, shader compiles
    n, t1 = 0, time.perf_counter()
    while n < min_renders or time.perf_counter() - t1 < min_seconds:
        once(ps[n % len(ps)])
        n += 1
    return n / (time.perf_counter() - t1)


def bare_rate(name: str, scene: MeshScene, camera: Camera, min_renders: int, min_seconds: float) -> float | None:
    """Renders/s of the least the backend's own library does for the same image (module notes)."""
    ps = poses(scene)
    rays = camera.rays().reshape(-1, 3)
    if name in ("embree", "open3d"):
        from renderers.raycast import RayCaster

        caster = RayCaster(scene, engine=name)

        def once(pose: Pose) -> None:
            d = np.ascontiguousarray(rays @ pose.R, np.float32)
            o = np.ascontiguousarray(np.broadcast_to(pose.center.astype(np.float32), d.shape))
            caster._trace(o, d)

        return _loop(once, ps, min_renders, min_seconds)
    if name == "moderngl":
        import moderngl

        from renderers._common import gl_projection, gl_view

        ctx = moderngl.create_standalone_context(backend="egl", require=330)
        prog = ctx.program(vertex_shader="#version 330\nuniform mat4 mvp; in vec3 in_pos;\n"
                                         "void main() { gl_Position = mvp * vec4(in_pos, 1.0); }",
                           fragment_shader="#version 330\nout vec4 c; void main() { c = vec4(1.0); }")
        vaos = []
        for part in scene.parts:
            pos = ctx.buffer(np.ascontiguousarray(part.vertices, np.float32).tobytes())
            ibo = ctx.buffer(np.ascontiguousarray(part.faces, np.uint32).tobytes())
            vaos.append(ctx.vertex_array(prog, [(pos, "3f", "in_pos")], index_buffer=ibo, index_element_size=4))
        W, H = camera.width, camera.height
        fbo = ctx.framebuffer(color_attachments=[ctx.renderbuffer((W, H), 3)],
                              depth_attachment=ctx.depth_renderbuffer((W, H)))
        cam = CameraModel.of(camera)

        def once(pose: Pose) -> None:
            fbo.use()
            ctx.enable(moderngl.DEPTH_TEST)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            prog["mvp"].write((gl_projection(cam, 0.1, 1000.0) @ gl_view(Rigid.of(pose))).T.astype(np.float32).tobytes())
            for vao in vaos:
                vao.render(moderngl.TRIANGLES)
            fbo.read(components=3, alignment=1)

        try:
            return _loop(once, ps, min_renders, min_seconds)
        finally:
            ctx.release()
    if name == "pyrender":
        r = renderers.create("pyrender", scene)  # its scene, camera node and offscreen renderer, used bare
        try:
            from renderers._common import gl_projection
            from renderers.pyrender_backend import _FLAGS, CV_TO_GL

            cam = CameraModel.of(camera)
            r._camera.P = gl_projection(cam, 0.1, 1000.0)
            r._offscreen.viewport_width, r._offscreen.viewport_height = camera.width, camera.height
            r._show(colour=True)

            def once(pose: Pose) -> None:
                r._scene.set_pose(r._cam_node, Rigid.of(pose).inverse_matrix() @ CV_TO_GL)
                r._offscreen.render(r._scene, flags=_FLAGS)

            return _loop(once, ps, min_renders, min_seconds)
        finally:
            r.close()
    return None


def time_open3d(scene: MeshScene, camera: Camera, min_renders: int, min_seconds: float) -> tuple[float, float] | None:
    try:
        import open3d as o3d
    except ImportError:
        return None
    ps = poses(scene)
    v, f = scene.merged
    t0 = time.perf_counter()
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f.astype(np.uint32)))

    def once(pose: Pose) -> None:
        d = (camera.rays() @ pose.R).reshape(-1, 3)
        rays = np.concatenate([np.broadcast_to(pose.center, d.shape), d], 1).astype(np.float32)
        rc.cast_rays(o3d.core.Tensor(rays))

    once(ps[0])
    build = time.perf_counter() - t0
    n, t1 = 0, time.perf_counter()
    while n < min_renders or time.perf_counter() - t1 < min_seconds:
        once(ps[n % len(ps)])
        n += 1
    return n / (time.perf_counter() - t1), build


def toufeng_mesh() -> tuple[str, MeshScene] | None:
    """The real ODM mesh of ../shared/data/odm-toufeng (photo texture), when it is there."""
    path = ROOT.parent / "shared" / "data" / "odm-toufeng" / "mesh" / "dsm_textured.ply"
    if not path.is_file():
        return None
    from meshloc.meshes.io import load_scene

    sc = load_scene(path)
    return "toufeng", sc


def table(rows: list[dict]) -> str:
    lines = ["| backend | mesh | triangles | size | renders/s | bare loop /s | bare / backend | "
             "Open3D / backend | build s |", "|---|---|---:|---|---:|---:|---:|---:|---:|"]

    def f(x, fmt):
        return "–" if x is None else format(x, fmt)

    for r in rows:
        lines.append(f"| {r['backend']} | {r['mesh']} | {r['triangles']:,} | {r['width']}x{r['height']} | "
                     f"{r['renders_per_s']:.2f} | {f(r.get('bare_per_s'), '.2f')} | {f(r.get('ratio_to_bare'), '.2f')} | "
                     f"{f(r.get('ratio_to_open3d'), '.2f')} | {r['build_s']:.2f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1e4 and 1e5 triangles at 640x480 only")
    ap.add_argument("--backends", default=",".join(renderers.BACKENDS), help="comma-separated backends")
    ap.add_argument("--sizes", default=None, help="comma-separated triangle counts (default: see the notes)")
    ap.add_argument("--no-toufeng", action="store_true", help="skip the real Toufeng mesh")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    sizes = [10_000, 100_000] if args.quick else [10_000, 100_000, 1_000_000, 2_500_000]
    if args.sizes:
        sizes = [int(float(x)) for x in args.sizes.split(",")]
    resolutions = [(640, 480)] if args.quick else [(640, 480), (1280, 960)]
    min_renders, min_seconds = (2, 1.0) if args.quick else (3, 3.0)
    names = [b for b in args.backends.split(",") if b]
    meshes: list[tuple[str, object]] = [(f"terrain {tri:.2g}", tri) for tri in sizes]
    if not args.quick and not args.no_toufeng:
        meshes.append(("toufeng", None))

    load0 = list(os.getloadavg())
    t_start = time.perf_counter()
    rows = []
    for label, tri in meshes:
        if tri is None:
            got = toufeng_mesh()
            if got is None:
                continue
            label, scene = got
        else:
            scene = terrain(tri)
        for W, H in resolutions if tri is not None else [(640, 480)]:
            cam = Camera.from_fov(W, H, 60.0)
            o3d = time_open3d(scene, cam, min_renders, min_seconds)
            for name in names:
                if name == "pyrender" and scene.n_faces > 16_000_000:
                    continue
                rate, build = time_backend(name, scene, cam, min_renders, min_seconds)
                bare = bare_rate(name, scene, cam, min_renders, min_seconds)
                row = dict(backend=name, mesh=label, triangles=scene.n_faces, width=W, height=H,
                           renders_per_s=rate, build_s=build, bare_per_s=bare,
                           ratio_to_bare=None if bare is None else bare / rate,
                           ratio_to_open3d=None if o3d is None else o3d[0] / rate)
                rows.append(row)
                print(f"{name:9s} {label:14s} {scene.n_faces:>9,d} tris {W}x{H}: {rate:7.2f} renders/s, "
                      f"bare {bare or 0:7.2f}/s, build {build:.2f} s, load {os.getloadavg()[0]:.2f}", flush=True)
            if o3d is not None:
                rows.append(dict(backend="open3d-raycast (peer)", mesh=label, triangles=scene.n_faces, width=W,
                                 height=H, renders_per_s=o3d[0], build_s=o3d[1]))
    try:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl")
        gl = ctx.info["GL_RENDERER"]
        ctx.release()
    except Exception as e:  # the table is still useful without the GL name
        gl = f"unknown ({type(e).__name__})"
    meta = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "gl": gl,
            "load_avg_start": load0, "load_avg_end": list(os.getloadavg()),
            "wall_s": round(time.perf_counter() - t_start, 1), "quick": args.quick}
    write_json_atomic(args.out, {"meta": meta, "rows": rows})
    print(f"\nCPU: {meta['cpu']}, {meta['cores']} cores; GL: {gl}; load {load0[0]:.2f} -> {meta['load_avg_end'][0]:.2f}\n")
    print(table(rows))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
