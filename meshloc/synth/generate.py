"""Write a synthetic city as a DATASET.md folder (``meshloc synth city``).

Layout of the output::

    dataset.json  mesh/city.glb  roads.osm  queries/q000.jpg ...  queries.txt  gt_poses.txt  priors.csv
    (the mesh, by ``mesh_format``: mesh/city.glb, mesh/tiles/tileset.json + tiles, or mesh/city.city.json)
    meta/params.json     the parameters and their digest (written last: marks a complete folder)
    meta/queries.csv     per query: category, hard flag, building share, appearance, prior error
    meta/hard_queries.txt the queries whose honest answer is probably no_fix, and why
    meta/stats.json      scene statistics and timings
    meta/overview.png    top-down plan: buildings, streets, trees, GT and prior positions
    .meshloc-synth.json  the marker: generator version, seed and digest (written first)

The text files (queries.txt, gt_poses.txt, priors.csv, roads.osm, meta/queries.csv) are
byte-identical for the same parameters. An existing folder is reused when its
``meta/params.json`` has the same digest and mesh format; anything else needs
``overwrite=True``, which only ever touches a folder that carries the marker
``.meshloc-synth.json`` (so ``--overwrite`` with a mistyped ``--out`` cannot delete someone's
``mesh/`` and ``queries/``), and then removes only the names in ``OUTPUTS``. The format is
recorded beside the digest, not in it, so the digest of a parameter set stays what it was.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from meshloc.errors import InputError
from meshloc.util.images import encode_image
from meshloc.util.files import atomic_path, write_bytes_atomic, write_json_atomic, write_text_atomic
from meshloc.synth.city import City, build_city
from meshloc.synth.export import FORMATS, MESH_NAMES, export_city_mesh
from meshloc.synth.params import GENERATOR_VERSION, CityParams, stage_rng
from meshloc.synth.queries import (QueryPlan, QueryRenderer, PriorErrors, appearance_dict, make_priors,
                                   plan_queries, sample_prior_errors)

MESH_NAME = MESH_NAMES["glb"]
# What this generator writes: removed (and only these) by overwrite.
OUTPUTS = ("dataset.json", "mesh", "queries", "queries.txt", "gt_poses.txt", "priors.csv", "roads.osm", "meta")
REQUIRED = ("dataset.json", "queries.txt", "gt_poses.txt", "priors.csv", "roads.osm", "meta/params.json")
MARKER = ".meshloc-synth.json"  # written first into every folder this generator fills


@dataclass(frozen=True)
class GenerateResult:
    root: Path
    reused: bool
    n_queries: int
    seconds: float
    stats: dict


def _params_record(p: CityParams, mesh_format: str) -> dict:
    return {"generator_version": GENERATOR_VERSION, "digest": p.digest(), "mesh_format": mesh_format,
            "params": p.to_json()}


def existing_digest(root: Path) -> str | None:
    return _existing_record(root).get("digest")


def _existing_record(root: Path) -> dict:
    f = root / "meta" / "params.json"
    try:
        rec = json.loads(f.read_text())
        return rec if isinstance(rec, dict) else {}
    except (OSError, ValueError):
        return {}


def generate_city_dataset(root: str | Path, p: CityParams, overwrite: bool = False,
                          log: Callable[[str], None] = lambda s: None, mesh_format: str = "glb") -> GenerateResult:
    """Generate (or reuse) the dataset folder ``root`` for parameters ``p``; the map mesh in
    ``mesh_format`` (``glb``, ``3dtiles`` or ``cityjson``)."""
    root = Path(root)
    t_start = time.perf_counter()
    if mesh_format not in FORMATS:
        raise ValueError(f"unknown mesh format {mesh_format!r} (one of {', '.join(FORMATS)})")
    if root.exists() and not root.is_dir():
        raise InputError(root, "exists and is not a folder")
    if root.is_dir() and any(root.iterdir()):
        rec = _existing_record(root)
        fmt = rec.get("mesh_format", "glb")  # folders from before the format was recorded are GLB
        complete = all((root / r).exists() for r in REQUIRED) and fmt in MESH_NAMES and (root / MESH_NAMES[fmt]).exists()
        if overwrite and not (root / MARKER).is_file():
            raise InputError(root, f"not made by `meshloc synth city` (no {MARKER}); --overwrite deletes nothing "
                                   "in it: choose another --out or empty the folder yourself")
        if not overwrite:
            if complete and rec.get("digest") == p.digest() and fmt == mesh_format:
                stats = json.loads((root / "meta" / "stats.json").read_text()) if (root / "meta" / "stats.json").is_file() else {}
                n = sum(1 for ln in (root / "queries.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#"))
                log(f"reusing {root} (same parameters, digest {p.digest()[:12]})")
                return GenerateResult(root, True, n, 0.0, stats)
            why = ("was made with other parameters" if complete and rec.get("digest") != p.digest() else
                   f"holds the map as {fmt}, not {mesh_format}" if complete
                   else "is not empty and not a complete synthetic city")
            raise InputError(root, f"output folder {why}; pass --overwrite to replace it")
        for name in OUTPUTS:
            q = root / name
            if q.is_dir():
                shutil.rmtree(q)
            elif q.exists():
                q.unlink()
    root.mkdir(parents=True, exist_ok=True)
    write_json_atomic(root / MARKER, {"generator": "meshloc synth city", **_params_record(p, mesh_format)})

    t0 = time.perf_counter()
    city = build_city(p)
    t_city = time.perf_counter() - t0
    log(f"city: {city.stats['buildings']} buildings, {city.stats['streets']} streets "
        f"({city.stats['street_length_m']:.0f} m), query scene {city.stats['query_scene']['triangles']} triangles / "
        f"{city.stats['query_scene']['texture_megapixels']} Mpx textures, map scene "
        f"{city.stats['map_scene']['triangles']} triangles / {city.stats['map_scene']['texture_megapixels']} Mpx "
        f"({t_city:.1f} s)")

    t0 = time.perf_counter()
    mesh_name = export_city_mesh(city, root, mesh_format)
    write_text_atomic(root / "roads.osm", city.osm())
    t_mesh = time.perf_counter() - t0

    t0 = time.perf_counter()
    qr = QueryRenderer(city)
    plans = plan_queries(city, qr, stage_rng(p.seed, "queries"))
    t_plan = time.perf_counter() - t0
    t0 = time.perf_counter()
    (root / "queries").mkdir(exist_ok=True)
    for k, plan in enumerate(plans):
        img = qr.render(plan, stage_rng(p.seed, "appearance", k))
        write_bytes_atomic(root / "queries" / plan.name, encode_image(img, ".jpg", plan.appearance.jpeg_quality))
    t_render = time.perf_counter() - t0
    log(f"queries: {len(plans)} planned in {t_plan:.1f} s, rendered in {t_render:.1f} s")

    errors = sample_prior_errors(p.prior, stage_rng(p.seed, "priors"), len(plans))
    priors = make_priors(plans, errors, city.frame, p.prior.heading_claimed_deg)
    _write_dataset(root, city, plans, priors, mesh_name)
    _write_meta(root, city, plans, errors)
    stats = dict(city.stats)
    stats["seconds"] = dict(stats["seconds"], city_total=round(t_city, 2), mesh_and_osm=round(t_mesh, 2),
                            plan_queries=round(t_plan, 2), render_queries=round(t_render, 2),
                            total=round(time.perf_counter() - t_start, 2))
    stats["queries"] = {c: sum(pl.category == c for pl in plans) for c in ("street", "off_street", "courtyard", "outside")}
    write_json_atomic(root / "meta" / "stats.json", stats)
    _overview(root / "meta" / "overview.png", city, plans, priors)
    write_json_atomic(root / "meta" / "params.json", _params_record(p, mesh_format))  # last: the folder is complete
    return GenerateResult(root, False, len(plans), time.perf_counter() - t_start, stats)


def _write_dataset(root: Path, city: City, plans: list[QueryPlan], priors, mesh_name: str = MESH_NAME) -> None:
    from meshloc.datasets import DatasetInfo, Query, write_dataset

    p = city.params
    n_hard = sum(pl.hard for pl in plans)
    info = DatasetInfo(
        name=f"synth-city-seed{p.seed}", kind="outdoor", crs=p.crs, origin=tuple(float(v) for v in p.origin),
        mesh=(mesh_name,), roads="roads.osm", source=f"meshloc synth city seed {p.seed}",
        license="CC0-1.0 (procedurally generated)",
        notes=(f"Generated city ({p.size}x{p.size} blocks). Queries are rendered from a more detailed scene than "
               f"the map mesh (x{1 / p.map_texture_scale:.1f} texture resolution, balconies, cars, pedestrians, "
               "street furniture) with sun shading, cast shadows, sky, exposure/white balance, blur, noise and JPEG; "
               "GT poses are exact (the render poses). Priors: GNSS-like errors (Gaussian core, heavy tail), "
               f"claimed accuracies as a receiver reports them. {n_hard} queries are deliberately far from the "
               "streets (see meta/hard_queries.txt)."),
    )
    queries = [Query(pl.name, pl.camera, root / "queries" / pl.name) for pl in plans]
    write_dataset(root, info, queries, gt={pl.name: pl.pose for pl in plans}, priors=priors)


def _write_meta(root: Path, city: City, plans: list[QueryPlan], errors: PriorErrors) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    ap_keys = list(appearance_dict(plans[0].appearance))
    w.writerow(["name", "category", "hard", "building_fraction", "dist_to_street_m", "prior_error_h_m",
                "prior_error_v_m", "prior_tail", "heading_error_deg", *ap_keys])
    dist = city.layout.network.distance_to_centreline(np.array([pl.pose.center[:2] for pl in plans]))
    for k, pl in enumerate(plans):
        ap = appearance_dict(pl.appearance)
        ap["white_balance"] = " ".join(f"{v:.4f}" for v in ap["white_balance"])
        w.writerow([pl.name, pl.category, int(pl.hard), f"{pl.building_fraction:.4f}", f"{dist[k]:.2f}",
                    f"{errors.horizontal[k]:.3f}", f"{errors.dz[k]:.3f}", int(errors.tail[k]),
                    f"{errors.heading_err[k]:.2f}" if errors.has_heading[k] else "",
                    *[f"{v:.4f}" if isinstance(v, float) else v for v in ap.values()]])
    write_text_atomic(root / "meta" / "queries.csv", buf.getvalue())
    lines = ["# Queries placed far from the streets the map samples its views along; the honest",
             "# answer for them is likely no_fix. name category distance_to_nearest_street_centreline_m"]
    for k, pl in enumerate(plans):
        if pl.hard:
            lines.append(f"{pl.name} {pl.category} {dist[k]:.2f}")
    write_text_atomic(root / "meta" / "hard_queries.txt", "\n".join(lines) + "\n")


def _overview(path: Path, city: City, plans: list[QueryPlan], priors) -> None:
    # An explicit Agg canvas: pyplot (and matplotlib.use) would switch the process-wide backend.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.collections import PolyCollection
    from matplotlib.figure import Figure

    L = city.layout
    fig = Figure(figsize=(9, 9), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for st, ln in zip(L.network.streets, L.network.lines):
        xy = np.asarray(ln.buffer(st.half_extent_m).exterior.coords) if st.sidewalk_m > 0 else None
        if xy is not None:
            ax.fill(xy[:, 0], xy[:, 1], color="#dddddd", zorder=1)
    for st, ln in zip(L.network.streets, L.network.lines):
        xy = np.asarray(ln.coords)
        style = {"primary": ("#d08020", 2.5), "residential": ("#777777", 1.5), "footway": ("#b08850", 1.0)}[st.highway]
        ax.plot(xy[:, 0], xy[:, 1], color=style[0], lw=style[1], zorder=2, ls="--" if st.highway == "footway" else "-")
    hs = np.array([b.height for b in L.buildings])
    pc = PolyCollection([b.footprint for b in L.buildings], array=hs, cmap="viridis", edgecolors="k", linewidths=0.4,
                        zorder=3)
    ax.add_collection(pc)
    fig.colorbar(pc, ax=ax, shrink=0.6, label="building height (m)")
    if L.trees:
        t = np.array([tr.xy for tr in L.trees])
        ax.scatter(t[:, 0], t[:, 1], s=12, c="#2e7d32", zorder=4, label="trees")
    for pl in plans:
        c = pl.pose.center
        f = pl.pose.forward
        col = "#c62828" if pl.hard else "#1565c0"
        ax.arrow(c[0], c[1], f[0] * 6, f[1] * 6, color=col, width=0.25, head_width=1.6, zorder=6)
        ax.text(c[0] + 1, c[1] + 1, pl.name.split(".")[0], fontsize=6, color=col, zorder=7)
        pr = priors.get(pl.name)
        if pr is not None and pr.local_xyz is not None:
            ax.plot([c[0], pr.local_xyz[0]], [c[1], pr.local_xyz[1]], color="#ff8f00", lw=0.7, zorder=5)
            ax.scatter([pr.local_xyz[0]], [pr.local_xyz[1]], marker="x", s=14, c="#ff8f00", zorder=5)
    ax.scatter([], [], marker="x", c="#ff8f00", label="GNSS prior")
    ax.plot([], [], color="#1565c0", label="query (GT, looking along arrow)")
    ax.plot([], [], color="#c62828", label="hard query")
    ax.set_aspect("equal")
    (x0, y0), (x1, y1) = L.city_bounds
    ax.set_xlim(x0 - 38, x1 + 38)
    ax.set_ylim(y0 - 38, y1 + 38)
    ax.set_xlabel("local x / east (m)")
    ax.set_ylabel("local y / north (m)")
    ax.set_title(f"synthetic city, seed {city.params.seed}: {len(L.buildings)} buildings, {len(plans)} queries")
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
