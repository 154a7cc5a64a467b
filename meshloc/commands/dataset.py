"""``meshloc dataset ...``: commands on dataset folders (DATASET.md layout)."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import typer

from meshloc.commands import ALLOW_OUTSIDE_PATHS, USER_ERROR_EXIT, user_errors

dataset_app = typer.Typer(help="Inspect dataset folders (DATASET.md layout).", no_args_is_help=True)


@dataclass(frozen=True)
class MeshStats:
    path: Path
    n_faces: int
    bounds: "object"  # (2, 3) float64 local bbox


def mesh_stats(ds) -> list[MeshStats]:
    """Face count and local bounding box of each mesh file, loaded as the localizer loads it."""
    from meshloc.meshes import io as mesh_io

    out = []
    for p in ds.mesh_paths:
        scene = mesh_io.load_scene([p], origin=ds.info.origin_array, crs=ds.info.crs, root=ds.root,
                                   allow_outside_paths=ds.allow_outside_paths)
        out.append(MeshStats(p, scene.n_faces, scene.bounds))
    return out


def summary_lines(ds, meshes: list[MeshStats]) -> list[str]:
    """The human-readable summary printed by ``dataset check``."""
    import numpy as np

    info, frame = ds.info, ds.frame
    lines = [f"dataset   {info.name} ({info.kind})"]
    if info.georeferenced:
        import pyproj

        lines.append(f"crs       {info.crs} ({pyproj.CRS.from_user_input(info.crs).name})")
    else:
        lines.append("crs       none (local frame, not georeferenced)")
    lines.append("origin    " + " ".join(f"{v:.3f}" for v in info.origin))
    n = len(ds.queries)
    n_gt = sum(q.name in ds.gt for q in ds.queries)
    n_pr = sum(q.name in ds.priors for q in ds.queries)
    lines.append(f"queries   {n} {'query' if n == 1 else 'queries'}: {n_gt} with GT pose, {n_pr} with prior")
    cams = Counter(f"{q.camera.model} {q.camera.width}x{q.camera.height}" for q in ds.queries)
    lines.append("cameras   " + ", ".join(f"{k} ({v})" for k, v in sorted(cams.items())))

    for i, m in enumerate(meshes):
        lo, hi = m.bounds
        rel = m.path.relative_to(ds.root) if m.path.is_relative_to(ds.root) else m.path
        lines.append(f"{'mesh' if i == 0 else '':<10}{rel}: {m.n_faces} faces; local bbox "
                     f"x [{lo[0]:.2f}, {hi[0]:.2f}] y [{lo[1]:.2f}, {hi[1]:.2f}] z [{lo[2]:.2f}, {hi[2]:.2f}] m")
        if frame.is_georeferenced:
            corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
            lat, lon, _ = frame.local_to_wgs84(corners)
            lines.append(f"{'':<10}  lat [{lat.min():.7f}, {lat.max():.7f}] lon [{lon.min():.7f}, {lon.max():.7f}]")
    lines.append(f"roads     {ds.roads_path if ds.roads_path is not None else 'none'}")

    priors = [p for p in ds.priors.values() if p.local_xyz is not None]
    if priors and meshes:
        lo = np.min([m.bounds[0] for m in meshes], axis=0)
        hi = np.max([m.bounds[1] for m in meshes], axis=0)
        xy = np.array([p.local_xyz[:2] for p in priors])
        inside = int(np.all((xy >= lo[:2]) & (xy <= hi[:2]), axis=1).sum())
        lines.append(f"priors    {inside} inside the mesh footprint bbox, {len(priors) - inside} outside")
    pairs = [(p, ds.gt[p.name]) for p in priors if p.name in ds.gt]
    if pairs:
        d = np.array([p.local_xyz - g.center for p, g in pairs])
        dh = np.hypot(d[:, 0], d[:, 1])
        text = f"prior-GT  {len(pairs)} pair{'s' if len(pairs) > 1 else ''}: horizontal median " \
               f"{np.median(dh):.2f} m (max {dh.max():.2f})"
        dv = np.abs(d[:, 2][np.isfinite(d[:, 2])])
        if len(dv):
            text += f", vertical median {np.median(dv):.2f} m (max {dv.max():.2f})"
        lines.append(text)
    return lines


def roads_problem(ds) -> str | None:
    """roads.osm parsed as a build would parse it (projected into the map's frame when it has a CRS)."""
    from meshloc.errors import MeshlocError
    from meshloc.mapping.roads import load_roads, read_osm

    p = ds.roads_path
    if p is None or not p.is_file():
        return None  # a missing file is one of validate()'s problems
    try:
        if ds.info.georeferenced:
            load_roads(p, ds.info.crs, ds.info.origin_array)
        else:
            read_osm(p)
    except MeshlocError as e:
        return str(e)
    return None


@user_errors
def check(directory: Path = typer.Argument(..., help="The dataset folder.", show_default=False),
          allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS) -> None:
    """Validate a dataset folder and print a summary (exit code 2 with one-line errors if invalid).

    Every query image is decoded in full (a truncated one is an error), roads.osm is parsed,
    and every path the folder names must stay inside it unless --allow-outside-paths.
    """
    from meshloc.datasets import Dataset

    ds = Dataset.load(directory, allow_outside_paths=allow_outside_paths)
    problems = ds.validate()
    roads = roads_problem(ds)
    if roads:
        problems.append(roads)
    if problems:
        for p in problems:
            typer.echo(f"error: {p}", err=True)
        raise typer.Exit(USER_ERROR_EXIT)
    meshes = mesh_stats(ds)
    for line in summary_lines(ds, meshes):
        typer.echo(line)
    typer.echo("valid")


dataset_app.command("check")(check)


def register(app: typer.Typer) -> None:
    app.add_typer(dataset_app, name="dataset")
