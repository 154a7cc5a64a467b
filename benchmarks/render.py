"""Render speed of every backend on the same textured terrain, at several mesh sizes.

    python benchmarks/render.py            # 1e4, 1e5, 1e6 triangles at 640x480 and 1280x960
    python benchmarks/render.py --quick    # 1e4, 1e5 triangles at 640x480

Writes benchmarks/results/render.json (one row per backend x triangles x size: backend,
triangles, width, height, renders_per_s, build_s) and prints a Markdown table.
``build_s`` is the time to the first image: constructor (GL context, uploads, BVH) plus the
first render, which is where pyrender uploads its meshes. ``renders_per_s`` counts the
renders after it (RGB + depth + face ids + mask, albedo, pinhole). Open3D's
RaycastingScene is timed as an outside peer (depth + ids only) when ``import open3d`` works.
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


def poses() -> list[Pose]:
    """Oblique views from 60 m above the terrain, the image filled with ground."""
    return [Pose.from_yaw_pitch([0, -20, 60], yaw, -35) for yaw in (0, 10, 20, 30)]


def time_backend(name: str, scene: MeshScene, camera: Camera, min_renders: int,
                 min_seconds: float) -> tuple[float, float]:
    ps = poses()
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


def time_open3d(scene: MeshScene, camera: Camera, min_renders: int, min_seconds: float) -> tuple[float, float] | None:
    try:
        import open3d as o3d
    except ImportError:
        return None
    ps = poses()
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


def table(rows: list[dict]) -> str:
    lines = ["| backend | triangles | size | renders/s | build s |", "|---|---:|---|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['backend']} | {r['triangles']:,} | {r['width']}x{r['height']} | "
                     f"{r['renders_per_s']:.2f} | {r['build_s']:.2f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1e4 and 1e5 triangles at 640x480 only")
    ap.add_argument("--backends", default=",".join(renderers.BACKENDS), help="comma-separated backends")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    sizes = [10_000, 100_000] if args.quick else [10_000, 100_000, 1_000_000]
    resolutions = [(640, 480)] if args.quick else [(640, 480), (1280, 960)]
    min_renders, min_seconds = (2, 1.0) if args.quick else (3, 3.0)
    names = [b for b in args.backends.split(",") if b]

    rows = []
    for tri in sizes:
        scene = terrain(tri)
        for W, H in resolutions:
            cam = Camera.from_fov(W, H, 60.0)
            for name in names:
                rate, build = time_backend(name, scene, cam, min_renders, min_seconds)
                rows.append(dict(backend=name, triangles=scene.n_faces, width=W, height=H,
                                 renders_per_s=rate, build_s=build))
                print(f"{name:9s} {scene.n_faces:>9,d} tris {W}x{H}: {rate:7.2f} renders/s, build {build:.2f} s",
                      flush=True)
            o3d = time_open3d(scene, cam, min_renders, min_seconds)
            if o3d is not None:
                rows.append(dict(backend="open3d-raycast", triangles=scene.n_faces, width=W, height=H,
                                 renders_per_s=o3d[0], build_s=o3d[1]))
    write_json_atomic(args.out, rows)
    try:
        import moderngl

        ctx = moderngl.create_standalone_context(backend="egl")
        gl = ctx.info["GL_RENDERER"]
        ctx.release()
    except Exception as e:  # the table is still useful without the GL name
        gl = f"unknown ({type(e).__name__})"
    print(f"\nCPU: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; GL: {gl}; "
          f"open3d: {'yes' if any(r['backend'] == 'open3d-raycast' for r in rows) else 'not installed'}\n")
    print(table(rows))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
