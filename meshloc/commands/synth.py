"""``meshloc synth ...``: synthetic benchmark data. ``synth city`` writes a generated city.

Heavy modules are imported inside the command so that ``meshloc --help`` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from meshloc.commands import user_errors

synth_app = typer.Typer(help="Generate synthetic benchmark datasets (DATASET.md folders).", no_args_is_help=True)


@synth_app.command("city")
@user_errors
def city(
    out: Path = typer.Option(..., "--out", help="Output dataset folder."),
    seed: int = typer.Option(0, "--seed", help="Random seed: the same seed gives the same city and queries."),
    size: int = typer.Option(3, "--size", min=1, max=40,
                             help="Blocks per side of the street grid (14 with --detail 0.5: a 1e7-triangle district)."),
    queries: int = typer.Option(24, "--queries", min=1, help="Number of query images."),
    width: int = typer.Option(640, "--width", min=64, help="Width of the widest query image (pixels)."),
    texture_ppm: float = typer.Option(24.0, "--texture-ppm", min=2.0,
                                      help="Facade texels per metre in the query scene (ground: 7/12 of it)."),
    map_scale: float = typer.Option(0.4, "--map-texture-scale", min=0.05, max=1.0,
                                    help="Map textures are this fraction of the query resolution."),
    detail: Optional[float] = typer.Option(None, "--detail", min=0.05,
                                           help="A district's dense mesh: walls and ground as grids of this step (m), "
                                                "parts cut to 64 m tiles. Default: one quad per wall."),
    artefacts: bool = typer.Option(False, "--artefacts",
                                   help="Photogrammetry-like map mesh: melted facades, blobby trees (labelled "
                                        "vegetation), holes; the map keeps the scene's face labels."),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace an existing output made with other parameters."),
    mesh_format: str = typer.Option("glb", "--format",
                                    help="Map mesh format: glb (mesh/city.glb), 3dtiles (mesh/tiles/tileset.json, "
                                         "GLB tiles under an ECEF root) or cityjson (mesh/city.city.json)."),
) -> None:
    """Generate a georeferenced city (map mesh, roads.osm, queries, GT poses, GNSS priors).

    The map mesh (mesh/city.glb, or the --format's) is simpler than the scene the queries are rendered from
    (lower texture resolution, no cars, pedestrians, balconies or street furniture) and the
    queries add sun and shadows, sky, exposure, white balance, blur, noise and JPEG. An
    existing folder made with the same parameters is reused.
    """
    from meshloc.synth import CityParams, generate_city_dataset
    from meshloc.synth.export import FORMATS

    if mesh_format not in FORMATS:
        raise typer.BadParameter(f"must be one of {', '.join(FORMATS)}, got {mesh_format!r}", param_hint="--format")
    p = CityParams(seed=seed, size=size, n_queries=queries, image_width=width, texture_ppm=texture_ppm,
                   ground_ppm=round(texture_ppm * 7 / 12, 4), map_texture_scale=map_scale, detail_m=detail,
                   artefacts=artefacts)
    res = generate_city_dataset(out, p, overwrite=overwrite, log=typer.echo, mesh_format=mesh_format)
    if not res.reused:
        typer.echo(f"wrote {res.root} ({res.n_queries} queries) in {res.seconds:.1f} s; "
                   f"overview: {res.root / 'meta' / 'overview.png'}")


def register(app: typer.Typer) -> None:
    app.add_typer(synth_app, name="synth")
