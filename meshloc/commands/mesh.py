"""``meshloc mesh ...``: operations on mesh files. ``mesh colorize`` paints a mesh from posed images.

Heavy modules are imported inside the commands so that ``meshloc --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import typer

from meshloc.commands import ALLOW_OUTSIDE_PATHS, fail, user_errors

mesh_app = typer.Typer(help="Mesh operations: colour a mesh from posed images.", no_args_is_help=True)

# Kept in step with meshloc.meshes.colorize.MODES / BLENDS / UNCOVERED (checked by tests/test_colorize.py).
Mode = Literal["texture", "vertex"]
Blend = Literal["best", "weighted"]
Uncovered = Literal["original", "grey"]
OUT_EXTENSIONS = (".glb", ".ply")


def _split_names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def read_name_file(path: Path) -> list[str]:
    """One image name per line (commas also split); blank lines and # comments are ignored."""
    from meshloc.errors import InputError

    if not path.is_file():
        raise InputError(path, "exclude file not found")
    names: list[str] = []
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0]
        names.extend(_split_names(line))
    return names


@mesh_app.command("colorize")
@user_errors
def colorize_cmd(
    images: Path = typer.Option(..., "--images",
                                help="Dataset folder (DATASET.md layout): its queries with gt_poses.txt are the sources."),
    out: Path = typer.Option(..., "--out", help="Output mesh: .glb (one texture per part) or .ply (one texture)."),
    mesh: Optional[list[Path]] = typer.Option(
        None, "--mesh", help="Mesh file(s) in the dataset's local frame (default: the dataset's own mesh; repeatable)."),
    exclude: Optional[list[str]] = typer.Option(
        None, "--exclude", help="Image names never used, comma-separated (repeatable): leave-one-out, folds."),
    exclude_file: Optional[Path] = typer.Option(None, "--exclude-file", help="File with image names never used, one a line."),
    folds: Optional[int] = typer.Option(None, "--folds", min=2,
                                        help="With --fold: split the queries round-robin (queries.txt order) into K folds..."),
    fold: Optional[int] = typer.Option(None, "--fold", min=0, help="...and exclude fold i (0-based)."),
    mode: Mode = typer.Option("texture", "--mode", help="texture: UV atlas per part; vertex: vertex colours."),
    texel_size: float = typer.Option(0.02, "--texel-size", min=1e-4, help="Texture mode: metres per texel."),
    max_edge: Optional[float] = typer.Option(None, "--max-edge", min=1e-4,
                                             help="Vertex mode: subdivide until no edge is longer (metres)."),
    blend: Blend = typer.Option("best", "--blend", help="best: highest-weight image; weighted: weighted mean."),
    min_view_cos: float = typer.Option(0.1, "--min-view-cos", min=0.0, max=0.999,
                                       help="Ignore views more grazing than this |cos(normal, ray)|."),
    occlusion_tol: float = typer.Option(0.03, "--occlusion-tol", min=0.0,
                                        help="Depth test tolerance in metres (plus 0.1% of the distance)."),
    pano_nadir: float = typer.Option(20.0, "--pano-nadir", min=0.0, max=89.0,
                                     help="Panoramas: ignore rays within this many degrees of straight down (tripod)."),
    image_width: Optional[int] = typer.Option(None, "--image-width", min=16,
                                              help="Downscale the source images (and cameras) to this width first."),
    uncovered: Uncovered = typer.Option("original", "--uncovered",
                                        help="Surface no image sees: keep the mesh's colour, or paint it grey."),
    stats_json: Optional[Path] = typer.Option(None, "--stats", help="Also write the statistics as JSON."),
    allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
) -> None:
    """Colour a mesh from the posed images of a dataset folder (visibility by ray-cast depth test).

    Every texel (or vertex) takes its colour from the image that sees it best (or a weighted
    blend); images in the exclude list are never read, so a query never sees its own pixels.
    Prints the coverage (share of the surface area seen by some image).
    """
    if out.suffix.lower() not in OUT_EXTENSIONS:
        raise typer.BadParameter(f"output must end in {' or '.join(OUT_EXTENSIONS)}, got {out.name!r}", param_hint="--out")
    if (folds is None) != (fold is None):
        raise typer.BadParameter("give --folds and --fold together", param_hint="--folds/--fold")
    if folds is not None and fold >= folds:
        raise typer.BadParameter(f"--fold must be below --folds ({folds}), got {fold}", param_hint="--fold")
    if mode == "texture" and max_edge is not None:
        raise typer.BadParameter("--max-edge is for --mode vertex", param_hint="--max-edge")

    import cv2

    from meshloc.meshes import colorize as col
    from meshloc.meshes import io as mesh_io
    from meshloc.datasets import Dataset
    from meshloc.util.images import read_rgb

    ds = Dataset.load(images, allow_outside_paths=allow_outside_paths)
    names = set()
    for item in exclude or []:
        names.update(_split_names(item))
    if exclude_file is not None:
        names.update(read_name_file(exclude_file))
    if folds is not None:
        from meshloc.evaluation.folds import fold_split

        if not 0 <= fold < folds:
            raise typer.BadParameter(f"--fold must be in [0, {folds}), got {fold}", param_hint="--fold")
        names.update(fold_split(ds.names, folds, seed=None)[fold])  # round-robin, in dataset order
    unknown = sorted(names - set(ds.names))
    if unknown:
        raise fail(f"{images / 'queries.txt'}: excluded image(s) not among the queries: {', '.join(unknown[:5])}")
    posed = [q for q in ds.queries if q.name in ds.gt]
    if not posed:
        raise fail(f"{images}: no query has a ground-truth pose in gt_poses.txt")

    if mesh:
        scene = mesh_io.load_scene(list(mesh), origin=ds.info.origin_array, crs=ds.info.crs,
                                   allow_outside_paths=allow_outside_paths)
    else:
        scene = mesh_io.load_dataset_scene(images, allow_outside_paths=allow_outside_paths)

    def source(q):
        if image_width is None or image_width == q.camera.width:
            return col.SourceImage(q.name, q.camera, ds.gt[q.name], q.image_path)
        cam = q.camera.scaled(image_width)
        if q.name in names:  # never read: no need to resample it
            return col.SourceImage(q.name, cam, ds.gt[q.name], q.image_path)
        img = cv2.resize(read_rgb(q.image_path), cam.size, interpolation=cv2.INTER_AREA)
        return col.SourceImage(q.name, cam, ds.gt[q.name], img)

    srcs = [source(q) for q in posed]
    try:
        out_scene, stats = col.colorize(
            scene, srcs, mode=mode, texel_size_m=texel_size, blend=blend, exclude=names,
            occlusion_tol_m=occlusion_tol, min_view_cos=min_view_cos, max_edge_m=max_edge,
            pano_nadir_deg=pano_nadir, uncovered=uncovered, progress=True)
    except ValueError as e:  # e.g. an atlas over the texture size limit
        raise fail(str(e)) from None
    if out.suffix.lower() == ".ply" and mode == "texture":
        out_scene = col.single_atlas(out_scene)
    mesh_io.save_scene(out_scene, out)
    s = stats.summary()
    seen = sum(1 for v in stats.samples_per_image.values() if v > 0)
    typer.echo(f"coverage {100 * stats.coverage:.1f}% of {stats.total_area_m2:.1f} m^2 "
               f"({stats.n_covered}/{stats.n_samples} {'texels' if mode == 'texture' else 'vertices'}; "
               f"{stats.n_faces_unseen} faces unseen); {len(stats.used)} images used ({seen} contributed), "
               f"{len(stats.excluded)} excluded, {len(ds.queries) - len(posed)} without a pose; "
               f"{stats.seconds['total']:.1f} s")
    if stats.texture_sizes:
        texels = sum(w * h for w, h in stats.texture_sizes)
        typer.echo(f"{len(stats.texture_sizes)} texture(s), {texels / 1e6:.2f} Mtexels at {texel_size} m")
    if stats_json is not None:
        from meshloc.util.files import write_json_atomic

        s["samples_per_image"] = stats.samples_per_image
        s["excluded"] = stats.excluded
        write_json_atomic(stats_json, s)
    typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(mesh_app, name="mesh")
