"""``meshloc ablate``: the initialization x matcher grid -> table.md/csv/json, runs/*, report.html.

    meshloc ablate --map MAP --dataset DIR --out OUT --strategies gfr,gfr-lfr,snn-lfr,gfr-snnr-lfr \\
        --matchers sift,xfeat-lighterglue --oracle --iterations-row 3 --queries 20 \\
        --drop-classes none,vegetation
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Optional

import typer

from meshloc.commands import ALLOW_OUTSIDE_PATHS, user_errors

DEFAULT_STRATEGIES = "gfr,gfr-lfr,snn-lfr,gfr-snnr-lfr"  # == meshloc.evaluation.ablation.DEFAULT_STRATEGIES (tested)


def split_list(text: str, what: str) -> tuple[str, ...]:
    items = tuple(x.strip() for x in text.split(",") if x.strip())
    if not items:
        raise typer.BadParameter(f"give at least one {what}", param_hint=f"--{what}s")
    return items


def register(app: typer.Typer) -> None:
    from meshloc.commands.evaluate import parse_thresholds

    @app.command("ablate")
    @user_errors
    def ablate_cmd(
        map_dir: Path = typer.Option(..., "--map", help="Map folder written by `meshloc map`."),
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder with queries, gt_poses.txt (and priors)."),
        out: Path = typer.Option(..., "--out", help="Output folder: table.md/csv/json, report.html, runs/<run>/."),
        strategies: str = typer.Option(DEFAULT_STRATEGIES, "--strategies",
                                       help="Initializations, comma separated (gfr, gfr-lfr, snn-lfr, gfr-snnr-lfr)."),
        matchers: str = typer.Option("xfeat-lighterglue", "--matchers", help="Local feature matchers, comma separated."),
        oracle: bool = typer.Option(False, "--oracle", help="Add oracle rows: refinement starts at the GT pose "
                                                            "(the upper bound of the refinement)."),
        preset: str = typer.Option("city", "--preset", help="Named localizer settings the rows start from "
                                                            "(meshloc.localization.config.PRESETS); options override them."),
        iterations: Optional[int] = typer.Option(None, "--iterations", min=1,
                                                 help="Render-match rounds of the plain rows. [preset: 1]"),
        iterations_row: Optional[int] = typer.Option(None, "--iterations-row", min=1,
                                                     help="Add rows with this many render-match rounds ..."),
        iterations_strategy: Optional[str] = typer.Option(None, "--iterations-strategy",
                                                          help="... of this strategy (default: gfr-snnr-lfr if "
                                                               "listed, else the last)."),
        drop_classes: Optional[str] = typer.Option(
            None, "--drop-classes", help="Semantic policies, comma separated, each a row per initialization and "
                                         "matcher: 'none' keeps every keypoint, 'vegetation' (or 'vegetation+water', "
                                         "classes: vegetation, water, dynamic) drops map-view keypoints on those "
                                         "labels. [preset: none]"),
        queries: Optional[int] = typer.Option(None, "--queries", min=1,
                                              help="Use N queries evenly spread over the list (default: all)."),
        thresholds: str = typer.Option("0.5,2;2,5;5,10", "--thresholds", help="'metres,degrees' pairs, ';'-separated."),
        top_k: Optional[int] = typer.Option(None, "--top-k", min=1,
                                            help="gfr / gfr-lfr: retrieval list length. [preset: 10]"),
        min_inliers: Optional[int] = typer.Option(None, "--min-inliers", min=4,
                                                  help="Accept a pose only with this many inliers. [preset: 30]"),
        max_reproj_px: Optional[float] = typer.Option(None, "--max-reproj-px",
                                                      help="... and a median inlier reprojection error up to this "
                                                           "(matching pixels). [preset: 2.0]"),
        max_size: Optional[int] = typer.Option(None, "--max-size", min=16,
                                               help="Longest image side for matching. [preset: 1000]"),
        max_keypoints: Optional[int] = typer.Option(None, "--max-keypoints", min=16,
                                                    help="Keypoints per image. [preset: 2048]"),
        solver: Optional[str] = typer.Option(None, "--solver",
                                             help="PnP solver: opencv, opencv-epnp, poselib. [preset: opencv]"),
        no_cache: bool = typer.Option(False, "--no-cache", help="Do not share work across runs (same results, "
                                                               "for checking)."),
        no_report: bool = typer.Option(False, "--no-report", help="Skip report.html."),
        workers: int = typer.Option(0, "--workers", min=0, help="0: this process; N: a local Dask cluster of N "
                                                                 "processes, each loading the map once."),
        scheduler: Optional[str] = typer.Option(None, "--scheduler", help="An existing Dask cluster."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
        resume: bool = typer.Option(False, "--resume", help="Continue an interrupted ablation into OUT (same grid, "
                                                            "map and dataset)."),
        allow_outside_paths: bool = ALLOW_OUTSIDE_PATHS,
    ) -> None:
        """Run every initialization x matcher on DATASET against MAP; write the Table-2-shaped table.

        Each finished query is journaled: Ctrl-C or SIGTERM keeps it (exit 130), --resume continues."""
        from meshloc.commands.localize import preset_config
        from meshloc.evaluation.ablation import AblationSpec, run_ablation
        from meshloc.evaluation.ablation.spec import parse_drop_policies

        strats = split_list(strategies, "strategy")
        base = preset_config(preset, {"top_k": top_k, "max_size": max_size, "max_keypoints": max_keypoints,
                                      "refine.min_inliers": min_inliers, "refine.max_reproj_px": max_reproj_px,
                                      "refine.solver": solver, "refine.iterations": iterations})
        spec = AblationSpec(strategies=tuple(s for s in strats if s != "oracle"), matchers=split_list(matchers, "matcher"),
                            oracle=oracle or "oracle" in strats, iterations_row=iterations_row,
                            iterations_strategy=iterations_strategy, n_queries=queries,
                            thresholds=tuple(parse_thresholds(thresholds)), base=base, cache=not no_cache,
                            drop_policies=None if drop_classes is None else parse_drop_policies(drop_classes))
        command = "meshloc " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
        res = run_ablation(map_dir, dataset, out, spec, progress=not quiet, report=not no_report,
                           log=typer.echo, command=command, workers=workers, scheduler=scheduler,
                           allow_outside_paths=allow_outside_paths, resume=resume)
        typer.echo("")
        typer.echo(res.table.to_markdown())
        files = ", ".join(str(out / f) for f in ("table.md", "table.csv", "table.json"))
        typer.echo(f"wrote {files}, {out / 'runs'}/ ({len(res.runs)} results folders) in {res.seconds:.0f} s")
        if not no_report:
            typer.echo(f"report: {out / 'report.html'}")
