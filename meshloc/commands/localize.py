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

from meshloc.commands import ALLOW_NETWORK, ALLOW_OUTSIDE_PATHS, user_errors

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
                 progress: bool = True, workers: int = 0, scheduler: str | None = None,
                 allow_outside_paths: bool = False, allow_network: str | None = None, resume: bool = False) -> str:
    """Localize, write the results folder, return the summary text."""
    from meshloc.evaluation.viz import MatchImageWriter
    from meshloc.localization.run import localize_queries

    t0 = time.perf_counter()
    results = localize_queries(map_dir, config, dataset, out, workers=workers, scheduler=scheduler,
                               progress=progress, names=names, on_query=MatchImageWriter(out) if viz else None,
                               allow_outside_paths=allow_outside_paths, allow_network=allow_network,
                               resume=resume)
    n_ok = sum(r.status == "ok" for r in results)
    reasons = Counter(r.reason.split(":")[0] for r in results if r.reason)
    lines = [f"{n_ok}/{len(results)} queries localized ({config.strategy}, {config.matcher}) "
             f"in {time.perf_counter() - t0:.1f} s"]
    if reasons:
        lines.append("no_fix: " + ", ".join(f"{k} {v}" for k, v in reasons.most_common()))
    lines.append(f"wrote {out}/poses.txt, {out}/results.csv" + (f", {out}/viz/" if viz else ""))
    n_internal = sum(1 for r in results if r.reason and r.reason.startswith("internal error"))
    if n_internal:
        lines.append(f"{n_internal} queries hit an internal error; tracebacks in {out}/errors.log")
    if (dataset / "gt_poses.txt").is_file():
        lines.append(f"score it with: meshloc evaluate --dataset {dataset} --results {out}")
    return "\n".join(lines)


def preset_config(preset: str, options: dict):
    """The preset's LocalizerConfig with every option that was given (not None) applied.

    ``options`` keys are LocalizerConfig fields, or ``refine.<field>`` / ``verify.<field>`` for the
    nested refinement and verification settings.
    """
    from meshloc.localization.config import config_from_preset

    top: dict = {}
    for k, v in options.items():
        if v is None:
            continue
        if k.startswith(("refine.", "verify.")):
            group, name = k.split(".", 1)
            top.setdefault(group, {})[name] = v
        else:
            top[k] = v
    return config_from_preset(preset, **top)


def parse_classes(text: str | None) -> tuple[str, ...] | None:
    """``"vegetation+water"`` (or comma separated) -> ("vegetation", "water"); "none" -> (); None stays None."""
    if text is None:
        return None
    items = tuple(x.strip() for x in text.replace("+", ",").split(",") if x.strip())
    return () if items == ("none",) else items


PRESET_HELP = "Named settings to start from (meshloc.localization.config.PRESETS: city, drone); options override them."


def register(app: typer.Typer) -> None:
    @app.command("localize")
    @user_errors
    def localize_cmd(
        map_dir: Path = typer.Option(..., "--map", help="Map folder written by `meshloc map`."),
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder with queries.txt (and priors.csv)."),
        out: Path = typer.Option(..., "--out", help="Results folder to write."),
        preset: str = typer.Option("city", "--preset", help=PRESET_HELP),
        strategy: Optional[Strategy] = typer.Option(None, "--strategy",
                                                    help="Initialization: gfr (retrieval top-1), gfr-lfr (top-k "
                                                         "re-ranked by local matches), snn-lfr (views near the "
                                                         "prior), gfr-snnr-lfr (top-50, 10 nearest the prior, "
                                                         "re-ranked), oracle (GT pose). [preset: gfr-snnr-lfr]"),
        matcher: Optional[str] = typer.Option(None, "--matcher", help="Local feature matcher. [preset]"),
        top_k: Optional[int] = typer.Option(None, "--top-k", min=1, help="gfr-lfr: retrieval candidates re-ranked "
                                                                           "by LFr. [preset: 10]"),
        snnr_keep: Optional[int] = typer.Option(None, "--snnr-keep", min=1,
                                                help="gfr-snnr-lfr: retrieved views nearest the prior kept for LFr. "
                                                     "[preset: 10]"),
        lfr_confirm: Optional[int] = typer.Option(None, "--lfr-confirm", min=1,
                                                  help="LFr ranks by the cheap match (mutual NN) and counts this many "
                                                       "of its best with the full matcher. [preset: 3]"),
        lfr_full: bool = typer.Option(False, "--lfr-full", help="LFr: the full matcher on every candidate."),
        min_inliers: Optional[int] = typer.Option(None, "--min-inliers", min=4,
                                                  help="Accept a pose only with this many PnP inliers. [preset: 30]"),
        max_reproj_px: Optional[float] = typer.Option(None, "--max-reproj-px",
                                                      help="... and a median inlier error up to this (matching "
                                                           "pixels). [preset: 2.0]"),
        iterations: Optional[int] = typer.Option(None, "--iterations", min=1,
                                                 help="Render-match-solve rounds (>1 re-renders at the new pose). "
                                                      "[preset: 1]"),
        solver: Optional[Solver] = typer.Option(None, "--solver", help="PnP solver: opencv (USAC MAGSAC++ + LM), "
                                                                        "opencv-epnp, poselib. [preset: opencv]"),
        max_size: Optional[int] = typer.Option(None, "--max-size", min=16,
                                               help="Longest image side for matching. [preset: 1000]"),
        render_scale: Optional[float] = typer.Option(None, "--render-scale",
                                                     help="Refinement render size as a fraction of the query's "
                                                          "(default: the matching resolution)."),
        backend: Optional[str] = typer.Option(None, "--backend", help="Renderer (default: the map's)."),
        descriptor: Optional[str] = typer.Option(None, "--descriptor",
                                                 help="Expected global descriptor; refused if the map has another."),
        weights: Optional[Path] = typer.Option(None, "--weights", help="Matcher weights (loftr, dedode, ...)."),
        gravity_tol: Optional[float] = typer.Option(None, "--gravity-tol",
                                                    help="Degrees (used when gravity is given). [preset: 5]"),
        min_confidence: Optional[float] = typer.Option(None, "--min-confidence", min=0.0, max=1.0,
                                                       help="Turn a fix whose calibrated confidence (P within "
                                                            "2 m, 5°) is below this into a no_fix. [preset: off]"),
        no_verify: bool = typer.Option(False, "--no-verify",
                                       help="Skip the verification of accepted poses (and their confidence and "
                                            "standard deviations): the inlier gate only."),
        drop_classes: Optional[str] = typer.Option(
            None, "--drop-classes", help="Semantic classes whose map-view keypoints are not matched, '+' or comma "
                                         "separated (vegetation, water, dynamic; 'none': keep all); needs a mesh "
                                         "with labels. [preset: none]"),
        viz: bool = typer.Option(False, "--viz", help="Write RESULTS/viz/<query>.png match images."),
        queries: Optional[str] = typer.Option(None, "--queries", help="Only these queries (comma separated)."),
        threads: Optional[int] = typer.Option(None, "--threads", min=1,
                                              help="Torch threads (1 is fastest when the cores are shared)."),
        workers: int = typer.Option(0, "--workers", min=0, help="0: this process; N: a local Dask cluster of N "
                                                                 "processes, each loading the map once."),
        scheduler: Optional[str] = typer.Option(None, "--scheduler", help="An existing Dask cluster, e.g. "
                                                                          "tcp://host:8786 (workers see the paths)."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
        resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run into OUT (same settings): "
                                                            "finished queries are kept, the rest are run."),
        allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
        allow_network: Optional[str] = ALLOW_NETWORK,
    ) -> None:
        """Localize the queries of DATASET against MAP; write poses.txt and results.csv to OUT.

        Each finished query is journaled at once: Ctrl-C or SIGTERM writes what finished (exit
        130) and --resume continues."""
        if workers and scheduler:
            raise typer.BadParameter("give --workers or --scheduler, not both", param_hint="--workers/--scheduler")
        config = preset_config(preset, {
            "strategy": strategy, "matcher": matcher, "top_k": top_k, "max_size": max_size, "backend": backend,
            "snnr_keep": snnr_keep, "lfr_confirm": lfr_confirm, "lfr_cheap": False if lfr_full else None,
            "descriptor": descriptor, "weights": None if weights is None else str(weights), "threads": threads,
            "refine.min_inliers": min_inliers, "refine.max_reproj_px": max_reproj_px,
            "refine.iterations": iterations, "refine.solver": solver, "refine.render_scale": render_scale,
            "refine.gravity_tol_deg": gravity_tol, "min_confidence": min_confidence,
            "verify.enabled": False if no_verify else None, "drop_classes": parse_classes(drop_classes),
        })
        typer.echo(run_localize(map_dir, dataset, out, config, viz, parse_names(queries), progress=not quiet,
                                workers=workers, scheduler=scheduler, allow_outside_paths=allow_outside_paths,
                                allow_network=allow_network, resume=resume))
