"""``meshloc evaluate``: score a results folder (or a bare pose file) against a dataset's GT."""

from __future__ import annotations

from pathlib import Path

import typer

from meshloc.commands import user_errors
from meshloc.errors import InputError
from meshloc.evaluation.funnel import funnel_sentence, funnel_summary
from meshloc.evaluation.metrics import DEFAULT_THRESHOLDS, evaluate, normalize_thresholds
from meshloc.util.files import write_json_atomic
from meshloc.datasets.poses import read_poses
from meshloc.datasets.results import load_results

DEFAULT_JSON_NAME = "metrics.json"


def parse_thresholds(text: str) -> list[tuple[float, float]]:
    """ "2,5;0.5,2" -> [(0.5, 2.0), (2.0, 5.0)] (metres, degrees; validated, ascending)."""
    out = []
    for part in text.split(";"):
        if not part.strip():
            continue
        fields = part.split(",")
        try:
            if len(fields) != 2:
                raise ValueError
            out.append((float(fields[0]), float(fields[1])))
        except ValueError:
            raise typer.BadParameter(f"{part.strip()!r} is not 'metres,degrees' (e.g. \"0.5,2;2,5\")",
                                     param_hint="--thresholds") from None
    try:
        return list(normalize_thresholds(out))
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--thresholds") from None


def run_evaluate(dataset: Path, results: Path, json_out: Path | None,
                 thresholds: list[tuple[float, float]]) -> str:
    """Evaluate, write the JSON, return the report text (table + funnel sentence)."""
    gt_path = dataset / "gt_poses.txt"
    if not dataset.is_dir():
        raise InputError(dataset, "not a dataset folder")
    if not gt_path.is_file():
        raise InputError(gt_path, "missing: evaluation needs ground-truth poses")
    gt = read_poses(gt_path)
    if not gt:
        raise InputError(gt_path, "no poses in the file")
    res = load_results(results)
    try:
        metrics = evaluate(res, gt, thresholds)
    except ValueError as e:
        raise InputError(results, str(e)) from None
    if json_out is None:
        json_out = (results if results.is_dir() else results.parent) / DEFAULT_JSON_NAME
    write_json_atomic(json_out, metrics.to_json())

    lines = [metrics.to_markdown()]
    sentence = funnel_sentence(funnel_summary([r for r in res if r.name in gt]))
    if sentence:
        lines += ["", "Funnel: " + sentence]
    extra = metrics.extra_results
    if extra:
        lines += ["", f"note: {len(extra)} result(s) without ground truth ignored (e.g. {extra[0]!r})"]
    run_file = results / "run.json" if results.is_dir() else None
    if run_file is not None and run_file.is_file():
        import json

        run = json.loads(run_file.read_text(encoding="utf-8"))
        if run.get("complete") is False:  # interrupted: the missing queries count as no_fix above
            lines += ["", f"warning: {results} holds an interrupted run ({run.get('n_queries')} of "
                          f"{run.get('n_planned')} queries); finish it with `meshloc localize ... --resume`"]
    lines += ["", f"wrote {json_out}"]
    return "\n".join(lines)


def register(app: typer.Typer) -> None:
    default_th = ";".join(f"{m:g},{d:g}" for m, d in DEFAULT_THRESHOLDS)

    @app.command("evaluate")
    @user_errors
    def evaluate_cmd(
        dataset: Path = typer.Option(..., "--dataset", help="Dataset folder with gt_poses.txt."),
        results: Path = typer.Option(..., "--results", help="Results folder (poses.txt + results.csv) "
                                     "or a bare visuallocalization.net pose file."),
        json_out: Path | None = typer.Option(None, "--json", help="Metrics JSON to write "
                                            f"(default: RESULTS/{DEFAULT_JSON_NAME})."),
        thresholds: str = typer.Option(default_th, "--thresholds",
                                       help="'metres,degrees' pairs separated by ';'."),
    ) -> None:
        """Recall at (m, °) thresholds, outliers, median/RMSE errors and timings."""
        typer.echo(run_evaluate(dataset, results, json_out, parse_thresholds(thresholds)))
