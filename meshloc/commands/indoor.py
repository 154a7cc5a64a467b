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
    from meshloc.datasets.folder import DatasetInfo, Query, write_dataset
    from meshloc.datasets.zind import build_scene, plot_floor
    from meshloc.errors import InputError
    from meshloc.mesh import save_scene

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


def register(app: typer.Typer) -> None:
    app.add_typer(indoor_app, name="indoor")
