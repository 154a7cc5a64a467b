"""``meshloc render``: render one view of a mesh (RGB, metric depth, hit mask) with any backend.

Heavy modules (mesh loading, renderers, OpenCV) are imported inside the command so that
``meshloc --help`` stays fast.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Literal, Optional, get_args

import typer

from meshloc.commands import ALLOW_OUTSIDE_PATHS, fail, user_errors

# Kept in step with renderers.BACKENDS / renderers.LIGHTING_MODES (checked by tests/test_cli.py);
# spelled out here so that `meshloc --help` does not import the renderers.
Backend = Literal["pyrender", "moderngl", "embree", "open3d"]
Lighting = Literal["albedo", "lit"]
BACKEND_NAMES = get_args(Backend)
LIGHTING_NAMES = get_args(Lighting)


def parse_camera(text: str):
    """``"MODEL width height params..."`` -> Camera, or one ``error: --camera: ...`` line (exit 2)."""
    from meshloc.geometry.camera import Camera, CameraError

    try:
        return Camera.from_colmap(text)
    except CameraError as e:
        raise fail(f"--camera: {e}") from None


def parse_pose_option(text: str):
    """``"qw qx qy qz tx ty tz"`` (world -> camera, as in pose files) -> Pose, or a usage error."""
    from meshloc.errors import InputError
    from meshloc.datasets.poses import parse_pose

    try:
        return parse_pose(text.split(), None, None)
    except InputError as e:
        raise typer.BadParameter(e.problem, param_hint="--pose") from None


def parse_origin(text: str):
    """``"x y z"`` -> float64 (3,), or a usage error."""
    import numpy as np

    try:
        v = np.array([float(t) for t in text.split()], dtype=np.float64)
    except ValueError:
        v = np.array([])
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise typer.BadParameter(f"expected 3 finite numbers 'x y z', got {text!r}", param_hint="--origin")
    return v


def write_render(prefix: str | Path, res) -> dict[str, Path]:
    """Write PREFIX_rgb.png, PREFIX_depth.npy (float32 metres, 0 = no hit), PREFIX_mask.png atomically."""
    import numpy as np

    from meshloc.util.images import encode_image
    from meshloc.util.files import save_npy_atomic, write_bytes_atomic

    prefix = str(prefix)
    paths = {k: Path(f"{prefix}_{k}{ext}") for k, ext in (("rgb", ".png"), ("depth", ".npy"), ("mask", ".png"))}
    images = {"rgb": res.rgb, "mask": np.where(res.mask, 255, 0).astype(np.uint8)}
    for k, img in images.items():
        write_bytes_atomic(paths[k], encode_image(img, ".png"))
    save_npy_atomic(paths["depth"], np.asarray(res.depth, dtype=np.float32))
    return paths


@user_errors
def render(
    out: str = typer.Option(..., "--out",
                            help="Output prefix: writes PREFIX_rgb.png, PREFIX_depth.npy, PREFIX_mask.png."),
    dataset: Optional[Path] = typer.Option(None, "--dataset",
                                           help="Dataset folder (DATASET.md layout): render its mesh."),
    query: Optional[str] = typer.Option(None, "--query", help="With --dataset: take camera and GT pose of this query."),
    mesh: Optional[list[Path]] = typer.Option(None, "--mesh",
                                              help="Mesh file(s) or tile folder(s) instead of a dataset (repeatable)."),
    camera: Optional[str] = typer.Option(None, "--camera",
                                         help='COLMAP camera, e.g. "PINHOLE 640 480 500 500 320 240".'),
    pose: Optional[str] = typer.Option(None, "--pose", help='World->camera pose "qw qx qy qz tx ty tz" (local frame).'),
    backend: Backend = typer.Option("embree", "--backend", help="Renderer backend."),
    lighting: Lighting = typer.Option("albedo", "--lighting", help="albedo: unlit colours; lit: headlight shading."),
    origin: Optional[str] = typer.Option(
        None, "--origin", help='With --mesh: subtract this "x y z" from the file\'s coordinates to get the local frame of '
                               '--pose (default 0; files in CRS coordinates get their rounded centre).'),
    width: Optional[int] = typer.Option(None, "--width", min=1,
                                        help="Render at this width (same field of view)."),
    allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
) -> None:
    """Render RGB, metric z-depth and the hit mask of one view and print the render time.

    Give --dataset with --query (or with --camera and --pose), or --mesh with --camera and --pose.

    --camera and --pose override the query's camera and GT pose.
    """
    if (dataset is None) == (not mesh):
        raise typer.BadParameter("give exactly one of --dataset and --mesh", param_hint="--dataset/--mesh")
    if query is not None and dataset is None:
        raise typer.BadParameter("--query needs --dataset", param_hint="--query")
    if origin is not None and dataset is not None:
        raise typer.BadParameter("--origin is for --mesh; a dataset has its own", param_hint="--origin")
    org = parse_origin(origin) if origin is not None else None
    cam = parse_camera(camera) if camera is not None else None
    pse = parse_pose_option(pose) if pose is not None else None

    t0 = time.perf_counter()
    if dataset is not None:
        from meshloc.datasets import Dataset

        ds = Dataset.load(dataset, allow_outside_paths=allow_outside_paths)
        if query is not None:
            try:
                q = ds.query(query)
            except KeyError:
                raise fail(f"{dataset}: no query named {query!r} in queries.txt") from None
            cam = q.camera if cam is None else cam
            if pse is None:
                if query not in ds.gt:
                    raise fail(f"{dataset}: query {query!r} has no GT pose; give --pose")
                pse = ds.gt[query]
    if cam is None or pse is None:
        missing = " and ".join(n for n, v in (("--camera", cam), ("--pose", pse)) if v is None)
        raise typer.BadParameter(f"{missing} required (or --dataset with --query)", param_hint=missing)

    import renderers
    from meshloc.meshes import io as mesh_io

    if dataset is not None:
        scene = mesh_io.load_dataset_scene(dataset, allow_outside_paths=allow_outside_paths)
    else:
        # an explicit origin means "the file is in those coordinates": always subtract it
        scene = mesh_io.load_scene([Path(m) for m in mesh], origin=org, shift_from_crs=org is not None,
                                   allow_outside_paths=allow_outside_paths)
        if org is None and scene.origin.any():  # auto-shifted CRS coordinates: say what --pose refers to
            typer.echo("local frame origin " + " ".join(f"{v:.3f}" for v in scene.origin)
                       + " (--pose is relative to it)")
    if width is not None:
        from meshloc.geometry.camera import CameraError

        try:
            cam = cam.scaled(width)
        except CameraError as e:
            raise fail(f"--width {width}: {e}") from None
    t_load = time.perf_counter() - t0

    t0 = time.perf_counter()
    try:
        r = renderers.create(backend, scene, lighting=lighting)
    except ImportError as e:  # a missing optional stack (GL, embree) is a user-facing condition
        raise fail(f"the {backend} renderer is not available: {e}") from None
    with r:
        t_setup = time.perf_counter() - t0
        res = r.render(cam, pse)
    paths = write_render(out, res)
    hit = float(res.mask.mean()) * 100
    typer.echo(f"rendered {cam.width}x{cam.height} {cam.model} with {backend} ({lighting}) in "
               f"{res.seconds * 1e3:.1f} ms; {hit:.1f}% of pixels hit "
               f"(scene load {t_load:.2f} s, renderer setup {t_setup:.2f} s, {scene.n_faces} faces)")
    for p in paths.values():
        typer.echo(f"wrote {p}")


def register(app: typer.Typer) -> None:
    app.command("render")(render)
