"""``meshloc localize``: localize every query of a dataset folder against a map folder.

Writes RESULTS/poses.txt (``ok`` queries, visuallocalization.net format), RESULTS/results.csv
(one row per query: status, reason, inliers, initialization, WGS84 estimate, stage times,
funnel), RESULTS/run.json (the settings) and with ``--viz`` RESULTS/viz/<query>.png.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path
from typing import Literal, Optional, get_args

import typer

from meshloc.commands import user_errors

# Spelled out so that `meshloc --help` imports nothing heavy; tests/test_localize.py checks
# that they equal meshloc.localization.strategies.STRATEGIES and meshloc.geometry.pnp.SOLVERS.
Strategy = Literal["gfr", "gfr-lfr", "snn-lfr", "gfr-snnr-lfr", "oracle"]
Solver = Literal["opencv", "opencv-epnp", "poselib"]
STRATEGY_NAMES = get_args(Strategy)
SOLVER_NAMES = get_args(Solver)


def parse_names(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise typer.BadParameter("give at least one query name", param_hint="--queries")
    return names


def run_localize(map_dir: Path, dataset: Path, out: Path, config, viz: bool, names: list[str] | None,
                 progress: bool = True) -> str:
    """Localize, write the results folder, return the summary text."""
    from meshloc.localization.localizer import Localizer

    t0 = time.perf_counter()
    with Localizer(map_dir, config) as loc:
        t_load = time.perf_counter() - t0
        results = loc.localize_dataset(dataset, out, viz=viz, progress=progress, names=names)
    n_ok = sum(r.status == "ok" for r in results)
    reasons = Counter(r.reason.split(":")[0] for r in results if r.reason)
    lines = [f"{n_ok}/{len(results)} queries localized ({config.strategy}, {config.matcher}); "
             f"map loaded in {t_load:.1f} s, {time.perf_counter() - t0:.1f} s in all"]
    if reasons:
        lines.append("no_fix: " + ", ".join(f"{k} {v}" for k, v in reasons.most_common()))
    lines.append(f"wrote {out}/poses.txt, {out}/results.csv" + (f", {out}/viz/" if viz else ""))
    if (dataset / "gt_poses.txt").is_file():
        lines.append(f"score it with: meshloc evaluate --dataset {dataset} --results {out}")
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    @app.command("localize")
    @user_errors
    def localize_cmd(
        map_dir: Path = typer.Option(..., "--map", help="Map folder written by `meshloc map`."),
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder with queries.txt (and priors.csv)."),
        out: Path = typer.Option(..., "--out", help="Results folder to write."),
        strategy: Strategy = typer.Option("gfr-snnr-lfr", "--strategy",
                                          help="Initialization: gfr (retrieval top-1), gfr-lfr (top-k re-ranked "
                                               "by local matches), snn-lfr (views near the prior), gfr-snnr-lfr "
                                               "(top-50, 5 nearest the prior, re-ranked), oracle (GT pose)."),
        matcher: str = typer.Option("xfeat-lighterglue", "--matcher", help="Local feature matcher."),
        top_k: int = typer.Option(10, "--top-k", min=1, help="gfr-lfr: retrieval candidates re-ranked by LFr."),
        min_inliers: int = typer.Option(30, "--min-inliers", min=4, help="Accept a pose only with this many "
                                                                         "PnP inliers."),
        iterations: int = typer.Option(1, "--iterations", min=1, help="Render-match-solve rounds (>1 re-renders "
                                                                      "at the new pose)."),
        solver: Solver = typer.Option("opencv", "--solver", help="PnP solver: opencv (USAC MAGSAC++ + LM), "
                                                                  "opencv-epnp, poselib."),
        max_size: int = typer.Option(1000, "--max-size", min=16, help="Longest image side for matching."),
        render_scale: Optional[float] = typer.Option(None, "--render-scale",
                                                     help="Refinement render size as a fraction of the query's "
                                                          "(default: the matching resolution)."),
        backend: Optional[str] = typer.Option(None, "--backend", help="Renderer (default: the map's)."),
        descriptor: Optional[str] = typer.Option(None, "--descriptor",
                                                 help="Expected global descriptor; refused if the map has another."),
        weights: Optional[Path] = typer.Option(None, "--weights", help="Matcher weights (loftr, dedode, ...)."),
        gravity_tol: float = typer.Option(5.0, "--gravity-tol", help="Degrees (used when gravity is given)."),
        viz: bool = typer.Option(False, "--viz", help="Write RESULTS/viz/<query>.png match images."),
        queries: Optional[str] = typer.Option(None, "--queries", help="Only these queries (comma separated)."),
        threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                              help="Torch threads (1 is fastest when the cores are shared)."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    ) -> None:
        """Localize the queries of DATASET against MAP; write poses.txt and results.csv to OUT."""
        from meshloc.localization.localizer import LocalizerConfig

        config = LocalizerConfig(strategy=strategy, matcher=matcher, top_k=top_k, min_inliers=min_inliers,
                                 iterations=iterations, solver=solver, max_size=max_size, render_scale=render_scale,
                                 backend=backend, descriptor=descriptor,
                                 weights=None if weights is None else str(weights), gravity_tol_deg=gravity_tol,
                                 threads=threads)
        typer.echo(run_localize(map_dir, dataset, out, config, viz, parse_names(queries), progress=not quiet))
