"""``meshloc indoor ...``: indoor maps. ``indoor zind`` turns a ZInD tour into dataset folders.

Heavy modules are imported inside the commands so that ``meshloc --help`` stays fast.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal, Optional

import typer

from meshloc.commands import user_errors

indoor_app = typer.Typer(help="Indoor maps: floor plans to labelled meshes and panorama datasets.",
                         no_args_is_help=True)

ZIND_LICENSE = ("ZInD Terms of Use (https://bridgedataoutput.com/zillowterms): academic / non-commercial "
                "research use only")
Layout = Literal["layout_complete", "layout_raw"]
MESH_PLY = "mesh/{floor}.ply"
MESH_GLB = "mesh/{floor}.glb"
TOPDOWN_PNG = "topdown.png"


def write_zind_dataset(floor, out: Path, symlink: bool = False, passages: bool = True):
    """One DATASET.md folder for a :class:`~meshloc.datasets.zind.ZindFloor`; returns the MeshScene written.

    Writes mesh/<floor>.ply (per-face ``label`` and colours; the one listed in dataset.json),
    mesh/<floor>.glb (one node per label), queries/ (the panoramas, copied or symlinked),
    queries.txt (EQUIRECTANGULAR), gt_poses.txt and topdown.png.
    """
    from meshloc.datasets.dataset import DatasetInfo, Query, write_dataset
    from meshloc.datasets.zind import build_scene, plot_floor
    from meshloc.errors import InputError
    from meshloc.meshes.io import save_scene

    missing = [p.image_path for p in floor.panos if not p.image_path.is_file()]
    if missing:
        raise InputError(missing[0], f"panorama not found ({len(missing)} of {len(floor.panos)} missing)")
    out.mkdir(parents=True, exist_ok=True)
    scene = floor.scene if passages else build_scene(floor.rooms, passages=False, warnings=floor.warnings)
    ply, glb = MESH_PLY.format(floor=floor.floor_id), MESH_GLB.format(floor=floor.floor_id)
    (out / "mesh").mkdir(exist_ok=True)
    save_scene(scene, out / ply)
    save_scene(scene, out / glb)
    if symlink:
        (out / "queries").mkdir(exist_ok=True)
        for p in floor.panos:
            dst = out / "queries" / p.name
            if dst.is_symlink() or dst.exists():
                dst.unlink()
            os.symlink(p.image_path.resolve(), dst)
    queries = [Query(p.name, p.camera, p.image_path) for p in floor.panos]
    cam_h = sorted({round(float(p.center[2]), 3) for p in floor.panos})
    info = DatasetInfo(
        name=floor.name, kind="indoor", crs=None, origin=(0.0, 0.0, 0.0), mesh=(ply,),
        source=f"ZInD tour {floor.tour_dir.name} ({floor.tour_dir}), {floor.floor_id}: rooms extruded from "
               f"{floor.layout}, doors/windows/openings from their wall triplets"
               + ("" if passages else ", interior passages closed"),
        license=ZIND_LICENSE,
        notes=("Local frame: ZInD global floor-plan coordinates x metres_per_coordinate with y mirrored "
               "(right-handed, z up, floor at z = 0; top-down view as floor_plans/*.png). Poses are "
               "ZInD's 2D annotations (x, y, heading) at the annotated camera height, level; secondary "
               "panoramas were localized semi-automatically, not surveyed. Panoramas with "
               "is_inside=false were taken from outside their room (e.g. a closet doorway). "
               f"{ply.replace('.ply', '.glb')} holds the same mesh with one node per label."),
        extra={"zind": {"tour": str(floor.tour_dir), "floor": floor.floor_id,
                        "meters_per_coordinate": floor.meters_per_coordinate,
                        "camera_height_m": cam_h,
                        "rooms": len(floor.rooms),
                        "outside_room": [p.name for p in floor.panos if not p.is_inside]}},
    )
    write_dataset(out, info, queries, gt={p.name: p.pose for p in floor.panos})
    plot_floor(floor, out / TOPDOWN_PNG)
    return scene


@indoor_app.command("zind")
@user_errors
def zind(
    tour_dir: Path = typer.Argument(..., help="ZInD tour folder (holds zind_data.json, panos/, floor_plans/)."),
    out: Path = typer.Option(..., "--out", help="Output dataset folder (one sub-folder per floor when there are several)."),
    floor: Optional[list[str]] = typer.Option(None, "--floor", help="Only this floor, e.g. floor_01 (repeatable)."),
    layout: Layout = typer.Option("layout_complete", "--layout",
                               help="Room geometry: layout_complete (partial rooms merged) or layout_raw."),
    symlink: bool = typer.Option(False, "--symlink", help="Symlink the panoramas into queries/ instead of copying."),
    closed: bool = typer.Option(False, "--closed",
                                help="Keep interior doors/openings closed labelled rectangles (watertight rooms) "
                                     "instead of holes one can see through."),
    camera_height: Optional[float] = typer.Option(
        None, "--assume-camera-height", min=0.1,
        help="Camera height in metres, for floors whose scale_meters_per_coordinate is null."),
) -> None:
    """Extrude a ZInD floor plan into a labelled room mesh and write a DATASET.md folder per floor.

    Each floor gets mesh/<floor>.ply and .glb (labels: floor, ceiling, wall, door, window, opening), queries/ with the panoramas, queries.txt (EQUIRECTANGULAR), gt_poses.txt and topdown.png (rooms, doors/windows, pano positions and centre-column headings).
    """
    from meshloc.datasets.zind import load_zind_tour

    floors = load_zind_tour(tour_dir, floors=floor or None, layout=layout, assume_camera_height_m=camera_height)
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
) -> None:
    """Render the indoor panorama database of a ZInD floor (grid inside the rooms) and write it."""
    from meshloc.datasets.zind import load_zind_tour
    from meshloc.indoor.database import DatabaseConfig, build_database, camera_height_from_poses, regions_from_zind
    from meshloc.evaluation.indoor import EvalConfig, read_rgb, texture_scene

    floors = load_zind_tour(tour_dir, floors=[floor] if floor else None)
    f = max(floors, key=lambda x: len(x.panos))
    cfg = DatabaseConfig(spacing=spacing, margin=margin, ring=_ring_spec(width, None, bands, features),
                         height=camera_height_from_poses([p.pose for p in f.panos]), keep_panoramas=keep_panoramas)
    scene = f.scene
    note = "label colours"
    if texture == "colorize":
        images = {p.name: read_rgb(p.image_path) for p in f.panos}
        scene, note, _ = texture_scene(scene, f.panos, images, set(exclude or ()), EvalConfig())
    elif texture != "labels":
        raise typer.BadParameter(f"--texture must be labels or colorize, got {texture!r}")
    db = build_database(scene, regions_from_zind(f), cfg)
    db.manifest["texture"] = note
    db.manifest["source"] = str(tour_dir)
    db.save(out)
    typer.echo(f"{f.floor_id}: {len(db)} panoramas in {len(set(db.room_ids))} rooms ({note}) -> {out}")


@indoor_app.command("eval")
@user_errors
def eval_cmd(
    zind: Path = typer.Option(..., "--zind", help="ZInD tour folder (holds zind_data.json)."),
    out: Path = typer.Option(..., "--out", help="Output folder: report.json, report.md, per_query.csv."),
    folds: int = typer.Option(4, "--folds", min=2, help="Folds of panoramas (each is the query set once)."),
    crops: int = typer.Option(4, "--crops", min=1, help="Perspective crops per panorama."),
    fov: float = typer.Option(90.0, "--fov", help="Horizontal field of view of the crops (degrees)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fold split and of the crops."),
    queries: str = typer.Option("crops", "--queries", help="Query kind: crops (perspective crops of the panoramas) or panoramas (the panoramas themselves)."),
    spacing: float = typer.Option(0.5, "--spacing", min=0.05, help="Database grid spacing (m)."),
    width: int = typer.Option(256, "--width", help="Database panorama width (pixels)."),
    top_k: int = typer.Option(16, "--top-k", min=1, help="Hypotheses kept from retrieval and re-ranked."),
    refine: str = typer.Option("search", "--refine", help="none, search (render-and-compare), pnp, pnp+search."),
    gravity: bool = typer.Option(True, "--gravity/--no-gravity",
                                 help="Give the localizer the crops' pitch and roll (as an IMU would)."),
    texture: str = typer.Option("colorize", "--texture", help="colorize (from the other folds) or labels."),
    floor: Optional[str] = typer.Option(None, "--floor", help="Floor id (default: the floor with most panoramas)."),
    max_queries: Optional[int] = typer.Option(None, "--max-queries", min=1, help="At most this many queries per fold (smoke runs)."),
) -> None:
    """Fold protocol on a ZInD tour: texture from the other folds, build the database, localize crops.

    Writes report.json (per stage retrieval / rerank / refine and subset all / textured / untextured: the keys of `meshloc evaluate`, error statistics, ambiguity strata, QPS), report.md and per_query.csv.
    """

    from meshloc.indoor.database import DatabaseConfig
    from meshloc.evaluation.indoor import EvalConfig, run_indoor_eval
    from meshloc.indoor.localize import LocalizeConfig
    from meshloc.indoor.refine import RefineConfig

    try:
        cfg = EvalConfig(folds=folds, crops=crops, fov_deg=fov, seed=seed, queries=queries, gravity=gravity,
                         texture=texture, max_queries_per_fold=max_queries,
                         database=DatabaseConfig(spacing=spacing, ring=_ring_spec(width, None, 32, "stats")),
                         localize=LocalizeConfig(top_k=top_k, refine=RefineConfig(mode=refine)))
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    report = run_indoor_eval(zind, out, cfg, floor_id=floor, log=typer.echo)
    from meshloc.evaluation.indoor import REPORT_MD

    typer.echo((out / REPORT_MD).read_text())
    typer.echo(f"{report['n_queries']} queries in {report['wall_s']:.0f} s -> {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(indoor_app, name="indoor")
