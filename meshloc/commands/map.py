"""``meshloc map plan | build | info``: plan, build (resumable, Dask-parallel) and inspect map folders.

Heavy modules are imported inside the commands so that ``meshloc --help`` stays fast.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal, Optional

import typer

from meshloc.commands import ALLOW_NETWORK, ALLOW_OUTSIDE_PATHS, fail, user_errors
from meshloc.commands.render import Backend
from meshloc.mapping.feature_store import DESCRIPTOR_BITS

map_app = typer.Typer(help="Build localization maps: viewpoints, renders, global descriptors, index.",
                      no_args_is_help=True)

Sampler = Literal["auto", "road", "grid"]
IndexKind = Literal["auto", "flat", "ivfpq"]
RoadPreset = Literal["all", "drive", "walk"]


def _opt_value(text: str):
    """A descriptor/index option value: JSON when it parses (numbers, lists, true), else the string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_options(items: list[str] | None, hint: str) -> dict:
    out = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise typer.BadParameter(f"expected KEY=VALUE, got {item!r}", param_hint=hint)
        out[key.strip()] = _opt_value(value)
    return out


def _config(preset: str, **kw):
    """The preset's MapConfig with every option that was given (not None)."""
    from meshloc.mapping.config import map_config_from_preset

    try:
        return map_config_from_preset(preset, **{k: v for k, v in kw.items() if v is not None})
    except ValueError as e:
        raise typer.BadParameter(str(e).removeprefix("MapConfig: ")) from None


# Options shared by plan and build (typer needs them spelled out per command). None: the preset's value.
_MAP_PRESET = typer.Option("city", "--preset", help="Named settings to start from (meshloc.mapping.config.PRESETS: "
                                                     "city = roads every 5 m at 1.6 m; drone = 20 m grid at 80 m, "
                                                     "pitch -60); the options below override them.")
_SPACING = typer.Option(None, "--spacing", help="Metres between viewpoints along the roads. [preset: 5]")
_YAWS = typer.Option(None, "--yaws", min=1, help="Views per point, equally spaced in yaw. [preset: 8]")
_HEIGHT = typer.Option(None, "--height", help="Camera height above the ground (m). [preset: 1.6]")
_PITCH = typer.Option(None, "--pitch", help="Camera pitch (deg, up positive; -60 for an oblique drone view). "
                                            "[preset: 0]")
_SAMPLER = typer.Option(None, "--sampler", help="road (OSM), grid, or auto: road when roads are available. "
                                                "[preset: auto]")
_GRID = typer.Option(None, "--grid-spacing", help="Grid sampler spacing (m; default --spacing).")
_ROADS = typer.Option(None, "--roads", help="OSM XML file (default: the dataset's roads.osm).")
_PRESET = typer.Option(None, "--road-preset", help="Which OSM highway classes to sample. [preset: all]")
_MAXV = typer.Option(None, "--max-views", min=1, help="Keep an evenly spread subset of this many views (quick tests).")
_MESH_MEMORY = typer.Option(None, "--mesh-memory",
                            help="Stream the mesh by tile under this cap (e.g. 4GiB): each view draws the tiles within "
                                 "--stream-radius. Default: load the whole mesh.")
_STREAM_RADIUS = typer.Option(None, "--stream-radius", min=1.0,
                              help="With --mesh-memory: metres around a view whose tiles are drawn. [preset: 200]")


def _memory(text: Optional[str]) -> Optional[int]:
    from meshloc.errors import InputError
    from meshloc.meshes.tiled import parse_bytes

    try:
        return parse_bytes(text)
    except InputError as e:
        raise typer.BadParameter(e.problem, param_hint="--mesh-memory") from None


@map_app.command("plan")
@user_errors
def plan_cmd(
    dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (DATASET.md layout)."),
    out: Path = typer.Option(Path("map_plan.png"), "--out", help="Plan view PNG to write."),
    preset: str = _MAP_PRESET, roads: Optional[Path] = _ROADS, spacing: Optional[float] = _SPACING,
    yaws: Optional[int] = _YAWS, height: Optional[float] = _HEIGHT, pitch: Optional[float] = _PITCH,
    sampler: Optional[Sampler] = _SAMPLER, grid_spacing: Optional[float] = _GRID,
    road_preset: Optional[RoadPreset] = _PRESET, max_views: Optional[int] = _MAXV,
    mesh_memory: Optional[str] = _MESH_MEMORY, stream_radius: Optional[float] = _STREAM_RADIUS,
    allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
) -> None:
    """Print how many views a build would render (and the dropped points) and plot them."""
    from meshloc.mapping import plan_map

    cfg = _config(preset, spacing=spacing, yaws=yaws, height=height, pitch=pitch, sampler=sampler,
                  grid_spacing=grid_spacing, roads=None if roads is None else str(roads), road_preset=road_preset,
                  max_views=max_views, mesh_memory=_memory(mesh_memory), stream_radius=stream_radius)
    plan = plan_map(dataset, cfg, allow_outside_paths=allow_outside_paths)
    typer.echo(f"sampler  {plan.sampler}")
    if plan.network is not None:
        typer.echo(f"roads    {len(plan.network)} segments, {plan.network.total_length_m:.0f} m (preset {road_preset})")
    typer.echo(f"points   {plan.n_points} sampled, {plan.n_points - sum(plan.dropped.values())} kept")
    typer.echo("dropped  " + ", ".join(f"{k} {v}" for k, v in plan.dropped.items()))
    sub = f" (subset of {plan.n_views_planned})" if plan.n_views_planned != plan.n_views else ""
    typer.echo(f"views    {plan.n_views}{sub}")
    typer.echo(f"wrote {plan.plot(out)}")


@map_app.command("build")
@user_errors
def build_cmd(
    dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (DATASET.md layout)."),
    out: Path = typer.Option(..., "--out", help="Map folder to write (new or empty, or see --resume/--overwrite)."),
    preset: str = _MAP_PRESET, roads: Optional[Path] = _ROADS, spacing: Optional[float] = _SPACING,
    yaws: Optional[int] = _YAWS, height: Optional[float] = _HEIGHT, pitch: Optional[float] = _PITCH,
    sampler: Optional[Sampler] = _SAMPLER, grid_spacing: Optional[float] = _GRID,
    road_preset: Optional[RoadPreset] = _PRESET, max_views: Optional[int] = _MAXV,
    mesh_memory: Optional[str] = _MESH_MEMORY, stream_radius: Optional[float] = _STREAM_RADIUS,
    camera: Optional[str] = typer.Option(None, "--camera",
                                         help='COLMAP camera of the rendered views, e.g. "PINHOLE 640 480 554.26 '
                                              '554.26 320 240". [preset: that one]'),
    backend: Optional[Backend] = typer.Option(None, "--backend", help="Renderer backend. [preset: embree]"),
    descriptor: Optional[str] = typer.Option(None, "--descriptor",
                                             help="Global descriptor (meshloc.retrieval registry). [preset: vlad-xfeat]"),
    descriptor_opt: Optional[list[str]] = typer.Option(None, "--descriptor-opt",
                                                       help="Descriptor option KEY=VALUE (repeatable)."),
    index: Optional[IndexKind] = typer.Option(None, "--index",
                                              help="FAISS index: flat (exact), ivfpq, or auto by size. [preset: auto]"),
    index_opt: Optional[list[str]] = typer.Option(None, "--index-opt", help="Index option KEY=VALUE (repeatable)."),
    keep_renders: bool = typer.Option(False, "--keep-renders", help="Also store every render as JPEG in renders/."),
    workers: int = typer.Option(0, "--workers", min=0,
                                help="0: one process (debugging); N: a local Dask cluster of N processes."),
    scheduler: Optional[str] = typer.Option(None, "--scheduler",
                                            help="Use an existing Dask cluster, e.g. tcp://host:8786 "
                                                 "(workers must see the dataset and map paths)."),
    chunk_size: Optional[int] = typer.Option(None, "--chunk-size", min=1,
                                             help="Views per task and per chunk file. [preset: 64]"),
    fit_views: Optional[int] = typer.Option(None, "--fit-views", min=1,
                                            help="Renders the descriptor is fitted on. [preset: 256]"),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the fit subset. [preset: 0]"),
    local_features: Optional[str] = typer.Option(None, "--local-features",
                                                 help="Local features stored per view for LFr and the first "
                                                      "refinement round: none, xfeat, sift, orb, disk, aliked. "
                                                      "[preset: xfeat]"),
    local_max_keypoints: Optional[int] = typer.Option(None, "--local-max-keypoints", min=16,
                                                      help="Keypoints stored per view. [preset: 1024]"),
    local_descriptor_bits: Optional[int] = typer.Option(None, "--local-descriptor-bits", min=2, max=8,
                                                        help="Bits per stored descriptor component (6: 56 bytes "
                                                             "a keypoint, 8: 72). [preset: 6]"),
    plugin: Optional[list[str]] = typer.Option(None, "--plugin",
                                               help="Module to import first, everywhere (custom descriptors)."),
    panorama: bool = typer.Option(False, "--panorama",
                                  help="One EQUIRECTANGULAR panorama per point instead of --yaws views (replaces "
                                       "--camera), described as a strip by pano-strip around --descriptor."),
    panorama_width: int = typer.Option(1024, "--panorama-width", min=64, help="Panorama width with --panorama."),
    resume: bool = typer.Option(False, "--resume", help="Continue an unfinished build with the same settings."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the map (or unfinished build) in --out."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
    allow_network: Optional[str] = ALLOW_NETWORK,
) -> None:
    """Build a map folder: viewpoints, renders, global descriptors, FAISS index, manifest."""
    from meshloc.mapping import build_map

    if workers and scheduler:
        raise typer.BadParameter("give --workers or --scheduler, not both", param_hint="--workers/--scheduler")
    if resume and overwrite:
        raise typer.BadParameter("give --resume or --overwrite, not both", param_hint="--resume/--overwrite")
    from meshloc.geometry.camera import Camera, CameraError

    try:
        if camera is not None:
            Camera.from_colmap(camera)
    except CameraError as e:  # one line, before the output folder exists (a huge one would not allocate)
        raise fail(f"--camera: {e}") from None
    cfg = _config(preset, spacing=spacing, yaws=yaws, height=height, pitch=pitch, sampler=sampler, grid_spacing=grid_spacing,
                  roads=None if roads is None else str(roads), road_preset=road_preset, max_views=max_views,
                  camera=camera, backend=backend, descriptor=descriptor,
                  descriptor_options=parse_options(descriptor_opt, "--descriptor-opt") if descriptor_opt else None,
                  index=index, index_options=parse_options(index_opt, "--index-opt") if index_opt else None,
                  keep_renders=keep_renders or None,
                  chunk_size=chunk_size, workers=workers, scheduler=scheduler, fit_views=fit_views, seed=seed,
                  local_features=local_features, local_max_keypoints=local_max_keypoints,
                  local_descriptor_bits=local_descriptor_bits, plugins=tuple(plugin) if plugin else None,
                  mesh_memory=_memory(mesh_memory), stream_radius=stream_radius)
    if panorama:
        cfg = cfg.panoramic(width=panorama_width)
    m = build_map(dataset, out, cfg, resume=resume, progress=progress, overwrite=overwrite,
                  log=lambda msg: typer.echo(msg, err=True), allow_outside_paths=allow_outside_paths,
                  allow_network=allow_network)
    typer.echo(m.summary())


@map_app.command("add-features")
@user_errors
def add_features_cmd(
    map_dir: Path = typer.Argument(..., help="Map folder."),
    family: str = typer.Option(..., "--family", help="Feature family to add: xfeat, sift, orb, disk, aliked."),
    max_keypoints: int = typer.Option(1024, "--max-keypoints", min=16, help="Keypoints stored per view."),
    bits: int = typer.Option(DESCRIPTOR_BITS, "--descriptor-bits", min=2, max=8,
                             help="Bits per stored descriptor component (6: 56 bytes a keypoint; 8: 72)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace this family's store if the map has one."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Store another matcher family's local features in an existing map (RGB from kept renders when
    there are any, depth by ray casting), for LFr and the first refinement round of that family."""
    from meshloc.mapping import MapFolder
    from meshloc.mapping.feature_store import add_features

    e = add_features(MapFolder.load(map_dir), family, max_keypoints, progress=progress, overwrite=overwrite, bits=bits)
    typer.echo(f"{family}: {e['n_keypoints']} keypoints in {e['n_views']} views "
               f"({e['keypoints_per_view']:.0f} per view, {e['bytes_per_view'] / 1024:.1f} KiB per view) "
               f"-> {map_dir}/features/{family}/")


@map_app.command("info")
@user_errors
def info_cmd(map_dir: Path = typer.Argument(..., help="Map folder."),
             verify: bool = typer.Option(False, "--verify", help="Also check every file's SHA-256 against the "
                                                                 "manifest (reads the whole map).")) -> None:
    """Print the manifest summary of a map: counts, dropped points, descriptor, index, build time, bbox.

    A map whose files are missing or not the sizes its manifest records is reported as damaged
    (exit code 2, naming the file); with --verify, so is one whose content differs.
    """
    from meshloc.mapping import check_map_files, manifest_summary, read_manifest

    m = read_manifest(map_dir)
    n = check_map_files(map_dir, m, verify=verify)
    typer.echo(manifest_summary(m, map_dir))
    if verify:
        checked = sum(isinstance(r, dict) and "sha256" in r for r in (m.get("files") or {}).values())
        typer.echo(f"verified   {checked} of {n} files match their SHA-256"
                   + ("" if checked == n else " (the others: sizes only, recorded by an older meshloc)")
                   if n else "verified   nothing: the manifest records no files (built by an older meshloc)")


def register(app: typer.Typer) -> None:
    app.add_typer(map_app, name="map")
