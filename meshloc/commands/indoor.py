"""``meshloc indoor ...``: indoor maps. ``indoor zind`` turns a ZInD tour into dataset folders.

Heavy modules are imported inside the commands so that ``meshloc --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import typer

from meshloc.commands import ALLOW_OUTSIDE_PATHS, user_errors

indoor_app = typer.Typer(help="Indoor maps: floor plans to labelled meshes and panorama datasets.",
                         no_args_is_help=True)

Layout = Literal["layout_complete", "layout_raw"]


@indoor_app.command("zind")
@user_errors
def zind(
    tour_dir: Path = typer.Argument(..., help="ZInD tour folder (holds zind_data.json, panos/, floor_plans/)."),
    out: Path = typer.Option(..., "--out", help="Output dataset folder (one sub-folder per floor when there are several)."),
    floor: Optional[list[str]] = typer.Option(None, "--floor", help="Only this floor, e.g. floor_01 (repeatable)."),
    layout: Layout = typer.Option("layout_complete", "--layout",
                               help="Room geometry: layout_complete (partial rooms merged) or layout_raw."),
    symlink: bool = typer.Option(False, "--symlink", help="Symlink the panoramas into queries/ instead of copying "
                                                          "(the links lead outside the dataset, so it then loads "
                                                          "only with --allow-outside-paths)."),
    closed: bool = typer.Option(False, "--closed",
                                help="Keep interior doors/openings closed labelled rectangles (watertight rooms) "
                                     "instead of holes one can see through."),
    camera_height: Optional[float] = typer.Option(
        None, "--assume-camera-height", min=0.1,
        help="Camera height in metres, for floors whose scale_meters_per_coordinate is null."),
    allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
) -> None:
    """Extrude a ZInD floor plan into a labelled room mesh and write a DATASET.md folder per floor.

    Each floor gets mesh/<floor>.ply and .glb (labels: floor, ceiling, wall, door, window, opening), queries/ with the panoramas, queries.txt (EQUIRECTANGULAR), gt_poses.txt and topdown.png (rooms, doors/windows, pano positions and centre-column headings).
    """
    from meshloc.datasets.zind import load_zind_tour, write_zind_dataset

    floors = load_zind_tour(tour_dir, floors=floor or None, layout=layout, assume_camera_height_m=camera_height,
                            allow_outside_paths=allow_outside_paths)
    for f in floors:
        dst = out if len(floors) == 1 else out / f.floor_id
        scene = write_zind_dataset(f, dst, symlink=symlink, passages=not closed)
        n_in = sum(p.is_inside for p in f.panos)
        typer.echo(f"{f.floor_id}: {len(f.rooms)} rooms, {scene.n_faces} faces, {len(f.panos)} panoramas "
                   f"({len(f.panos) - n_in} outside their room), {f.meters_per_coordinate:.4f} m per unit -> {dst}")
        for w in f.warnings:
            typer.echo(f"warning: {w}", err=True)



# ---------------------------------------------------------------------------- database and evaluation
def _ring_spec(width: int, columns: int | None, bands: int, features: str):
    from meshloc.indoor.rings import RingSpec

    return RingSpec(width=width, columns=columns or width // 2, bands=bands, features=features)


@indoor_app.command("build")
@user_errors
def build(
    tour_dir: Path = typer.Argument(..., help="ZInD tour folder (holds zind_data.json)."),
    out: Path = typer.Option(..., "--out", help="Output database folder (manifest.json is written last)."),
    floor: Optional[str] = typer.Option(None, "--floor", help="Floor id (default: the floor with most panoramas)."),
    spacing: float = typer.Option(0.5, "--spacing", min=0.05, help="Grid spacing in metres."),
    margin: float = typer.Option(0.3, "--margin", min=0.0, help="Minimum distance of grid points from walls (m)."),
    width: int = typer.Option(256, "--width", help="Panorama width in pixels (height = width / 2)."),
    bands: int = typer.Option(32, "--bands", help="Latitude bands of the feature rings."),
    features: str = typer.Option("stats", "--features", help="Ring features: stats (colour + edges) or edges."),
    texture: str = typer.Option("labels", "--texture",
                                help="labels: label colours; colorize: texture from the tour's panoramas."),
    exclude: Optional[list[str]] = typer.Option(None, "--exclude", help="Panorama names not used for texturing."),
    keep_panoramas: bool = typer.Option(False, "--keep-panoramas", help="Also write the rendered panoramas."),
    local_views: int = typer.Option(0, "--local-views", min=0,
                                    help="Level 90-degree views per place whose XFeat descriptors are stored for "
                                         "local-feature retrieval (0: none; the indoor preset uses 8)."),
    allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
) -> None:
    """Render the indoor panorama database of a ZInD floor (grid inside the rooms) and write it."""
    from meshloc.datasets.zind import load_zind_tour, main_floor
    from meshloc.evaluation.folds import texture_scene
    from meshloc.evaluation.indoor import IndoorEvalConfig
    from meshloc.indoor.database import DatabaseConfig, build_database, camera_height_from_poses
    from meshloc.util.images import read_rgb

    f = main_floor(load_zind_tour(tour_dir, floors=[floor] if floor else None,
                                  allow_outside_paths=allow_outside_paths), floor)
    from meshloc.indoor.local import LocalViews

    cfg = DatabaseConfig(spacing=spacing, margin=margin, ring=_ring_spec(width, None, bands, features),
                         height=camera_height_from_poses([p.pose for p in f.panos]), keep_panoramas=keep_panoramas,
                         local=LocalViews(yaws=local_views) if local_views else None)
    scene = f.scene
    note = "label colours"
    if texture == "colorize":
        images = {p.name: read_rgb(p.image_path) for p in f.panos}
        scene, note, _ = texture_scene(scene, f.panos, images, set(exclude or ()), IndoorEvalConfig())
    elif texture != "labels":
        raise typer.BadParameter(f"--texture must be labels or colorize, got {texture!r}")
    db = build_database(scene, f.rooms, cfg)
    db.manifest["texture"] = note
    db.manifest["source"] = str(tour_dir)
    db.save(out)
    typer.echo(f"{f.floor_id}: {len(db)} panoramas in {len(set(db.room_ids))} rooms ({note}) -> {out}")


@indoor_app.command("eval")
@user_errors
def eval_cmd(
    zind: Path = typer.Option(..., "--zind", help="ZInD tour folder (holds zind_data.json)."),
    out: Path = typer.Option(..., "--out", help="Output folder: report.json, report.md, per_query.csv (and errors.log "
                                                "when a query hit a bug)."),
    preset: str = typer.Option("indoor", "--preset", help="Named settings to start from "
                                                          "(meshloc.evaluation.indoor.PRESETS: indoor, 480 x 360 crops "
                                                          "on 2 cm texels; indoor-320, the earlier 320 x 240 crops on "
                                                          "4 cm texels; indoor-photos, indoor-photos-check and "
                                                          "indoor-photos-strict, experimental: renders coloured from "
                                                          "the nearest photos under three gates, README); options "
                                                          "override them."),
    folds: Optional[int] = typer.Option(None, "--folds", min=2,
                                        help="Folds of panoramas (each is the query set once). [preset: 4]"),
    crops: Optional[int] = typer.Option(None, "--crops", min=1, help="Perspective crops per panorama. [preset: 4]"),
    fov: Optional[float] = typer.Option(None, "--fov", help="Horizontal field of view of the crops (degrees). "
                                                            "[preset: 90]"),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the fold split and of the crops. [preset: 0]"),
    queries: Optional[str] = typer.Option(None, "--queries",
                                          help="Query kind: crops (perspective crops of the panoramas) or panoramas "
                                               "(the panoramas themselves). [preset: crops]"),
    spacing: Optional[float] = typer.Option(None, "--spacing", min=0.05, help="Database grid spacing (m). [preset: 0.5]"),
    width: Optional[int] = typer.Option(None, "--width", help="Database panorama width (pixels). [preset: 256]"),
    top_k: Optional[int] = typer.Option(None, "--top-k", min=1,
                                        help="Hypotheses kept from retrieval and re-ranked. [preset: 16]"),
    local_views: Optional[int] = typer.Option(None, "--local-views", min=0,
                                              help="Level views per place whose XFeat features are stored for "
                                                   "local-feature retrieval (0: rings only). [preset: 8]"),
    refine: Optional[str] = typer.Option(None, "--refine", help="none, search (render-and-compare), pnp, pnp+search, "
                                                                "verify (PnP at distinct places + the uniqueness "
                                                                "gate). [preset: verify]"),
    gravity: Optional[bool] = typer.Option(None, "--gravity/--no-gravity",
                                           help="Give the localizer the crops' pitch and roll (as an IMU would). "
                                                "[preset: yes]"),
    texture: Optional[str] = typer.Option(None, "--texture", help="colorize (from the other folds) or labels. "
                                                                  "[preset: colorize]"),
    floor: Optional[str] = typer.Option(None, "--floor", help="Floor id (default: the floor with most panoramas)."),
    max_queries: Optional[int] = typer.Option(None, "--max-queries", min=1, help="At most this many queries per fold (smoke runs)."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run into OUT (same tour, floor and "
                                                        "settings): finished queries are kept, finished folds are "
                                                        "not rebuilt."),
    allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
) -> None:
    """Fold protocol on a ZInD tour: texture from the other folds, build the database, localize crops.

    Writes report.json (per stage retrieval / rerank / refine and subset all / textured / untextured: the keys of `meshloc evaluate`, error statistics, ambiguity strata, QPS), report.md and per_query.csv, all three at the end. Each finished query is journaled in OUT/.journal.jsonl at once: Ctrl-C or SIGTERM keeps it (exit 130) and --resume continues; a query that hits a bug is a no_fix "internal error: ..." with its traceback in OUT/errors.log.
    """
    from meshloc.evaluation.folds import REPORT_MD
    from meshloc.evaluation.indoor import indoor_config_from_preset, run_indoor_eval

    top = {"folds": folds, "crops": crops, "fov_deg": fov, "seed": seed, "queries": queries, "gravity": gravity,
           "texture": texture, "max_queries_per_fold": max_queries}
    overrides = {k: v for k, v in top.items() if v is not None}
    if spacing is not None or width is not None or local_views is not None:
        overrides["database"] = {k: v for k, v in (("spacing", spacing),) if v is not None}
        if width is not None:
            overrides["database"]["ring"] = {"width": width, "columns": width // 2}
        if local_views is not None:
            overrides["database"]["local"] = {"yaws": local_views} if local_views else None
    loc = {k: v for k, v in (("top_k", top_k),) if v is not None}
    if refine is not None:
        loc["refine"] = {"mode": refine}
    if loc:
        overrides["localize"] = loc
    try:
        cfg = indoor_config_from_preset(preset, **overrides)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    if cfg.queries == "panoramas":  # the tour's real panoramas as queries: the panoramic pipeline
        from meshloc.evaluation.panoramas import run_panorama_eval

        report = run_panorama_eval(zind, out, cfg, floor_id=floor, log=typer.echo,
                                   allow_outside_paths=allow_outside_paths, resume=resume)
    else:
        report = run_indoor_eval(zind, out, cfg, floor_id=floor, log=typer.echo,
                                 allow_outside_paths=allow_outside_paths, resume=resume)
    typer.echo((out / REPORT_MD).read_text())
    typer.echo(f"{report['n_queries']} queries in {report['wall_s']:.0f} s -> {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(indoor_app, name="indoor")
