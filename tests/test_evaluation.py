"""Evaluation metrics against hand-computed values, report formats, and `meshloc evaluate`."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import typer
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from meshloc.commands import evaluate as evaluate_cmd
from meshloc.evaluation.funnel import funnel_sentence, funnel_summary
from meshloc.evaluation.metrics import evaluate
from meshloc.geometry.pose import Pose
from meshloc.datasets.results import QueryResult, write_results

EXPECTED_KEYS = ["n_queries", "n_no_fix", "thresholds", "recall", "wrong_fixes", "outliers", "median_t_m", "median_r_deg",
                 "rmse_t_m", "rmse_r_deg", "t_init_s_median", "t_refine_s_median"]


def _gt_pose(seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    return Pose.from_center(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.uniform(-100, 100, 3))


def _perturbed(gt: Pose, t_err: float, r_err_deg: float, seed: int) -> Pose:
    """A pose whose centre is t_err from gt's and whose R_est R_gt^T turns r_err_deg about a random axis."""
    rng = np.random.default_rng(seed)
    axis, offset = rng.normal(size=3), rng.normal(size=3)
    dR = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.radians(r_err_deg)).as_matrix()
    return Pose.from_center(dR @ gt.R, gt.center + offset / np.linalg.norm(offset) * t_err)


def _ok(name: str, pose: Pose, **kw) -> QueryResult:
    return QueryResult(name=name, status="ok", pose=pose, **kw)


def _case() -> tuple[list[QueryResult], dict[str, Pose]]:
    """8 GT queries with known (t m, r deg) errors; see the table in test_hand_computed_case."""
    gt = {f"q{i}": _gt_pose(i) for i in range(1, 9)}
    q1_flipped = Pose.from_qt(-gt["q1"].qvec, gt["q1"].t)  # -q is the same rotation
    res = [
        _ok("q1", q1_flipped, t_init_s=0.1, t_refine_s=1.0),
        _ok("q2", _perturbed(gt["q2"], 0.45, 1.5, 2), t_init_s=0.2, t_refine_s=2.0),
        _ok("q3", _perturbed(gt["q3"], 0.1, 181.0, 3), t_init_s=0.3, t_refine_s=3.0),  # reads as 179°
        _ok("q4", _perturbed(gt["q4"], 3.0, 4.0, 4), t_init_s=0.4, t_refine_s=4.0),
        _ok("q5", _perturbed(gt["q5"], 1.2, 2.5, 5), t_init_s=0.5, t_refine_s=5.0),
        _ok("q6", _perturbed(gt["q6"], 0.2, 0.5, 6), t_init_s=0.6, t_refine_s=6.0),
        QueryResult(name="q7", status="no_fix", reason="too few inliers", t_init_s=0.7),
        # q8: missing from the results
        _ok("q9", _gt_pose(9), t_init_s=100.0, t_refine_s=100.0),  # no GT: ignored, times too
    ]
    return res, gt


def test_hand_computed_case() -> None:
    res, gt = _case()
    m = evaluate(res, gt)
    # q: (t, r): q1 (0, 0), q2 (0.45, 1.5), q3 (0.1, 179), q4 (3, 4), q5 (1.2, 2.5), q6 (0.2, 0.5), q7/q8 inf
    errs = {e.name: (e.t_m, e.r_deg) for e in m.errors}
    assert errs["q1"] == pytest.approx((0.0, 0.0), abs=1e-6)
    assert errs["q3"] == pytest.approx((0.1, 179.0), abs=1e-6)
    assert errs["q7"] == errs["q8"] == (math.inf, math.inf)
    assert [e.status for e in m.errors] == ["ok"] * 6 + ["no_fix", "missing"]

    assert m.thresholds == ((0.25, 2.0), (0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
    # within: (0.25,2): q1 q6; (0.5,2): + q2; (2,5): + q5; (5,10): + q4
    assert m.recall == pytest.approx([2 / 8, 3 / 8, 4 / 8, 5 / 8])
    assert m.outliers == pytest.approx(3 / 8)  # q3 (179°), q7 no_fix, q8 missing
    assert (m.n_queries, m.n_no_fix) == (8, 2)
    # sorted t: 0 .1 .2 .45 | 1.2 3 inf inf ; sorted r: 0 .5 1.5 2.5 | 4 179 inf inf
    assert m.median_t_m == pytest.approx((0.45 + 1.2) / 2)
    assert m.median_r_deg == pytest.approx((2.5 + 4.0) / 2)
    # RMSE over q1 q2 q4 q5 q6 (within 5 m, 10°)
    assert m.rmse_t_m == pytest.approx(math.sqrt((0 + 0.45**2 + 3.0**2 + 1.2**2 + 0.2**2) / 5))
    assert m.rmse_r_deg == pytest.approx(math.sqrt((0 + 1.5**2 + 4.0**2 + 2.5**2 + 0.5**2) / 5))

    j = m.to_json()
    assert list(j) == EXPECTED_KEYS
    json.dumps(j, allow_nan=False)
    assert j["thresholds"] == [[0.25, 2.0], [0.5, 2.0], [2.0, 5.0], [5.0, 10.0]]
    assert j["recall"] == [0.25, 0.375, 0.5, 0.625] and j["outliers"] == 0.375
    # ok beyond (5 m, 10°): q3 only (0.1 m but 179°); q7 no_fix and q8 missing are not fixes
    assert j["wrong_fixes"] == m.wrong_fixes == 1
    assert _markdown_values(m.to_markdown())["wrong fixes (ok beyond 5 m, 10°)"] == "1"
    assert j["median_t_m"] == 0.825 and j["median_r_deg"] == 3.25
    assert j["rmse_t_m"] == round(math.sqrt(10.6825 / 5), 3) and j["rmse_r_deg"] == round(math.sqrt(4.95), 3)
    # times over the GT queries that have them (q9 excluded): init q1..q7, refine q1..q6
    assert j["t_init_s_median"] == 0.4 and j["t_refine_s_median"] == 3.5

    d = m.details()
    assert (d["n_ok"], d["n_no_fix_reported"], d["n_missing"], d["n_wrong"]) == (6, 1, 1, 1)
    assert d["n_within"] == [2, 3, 4, 5] and d["extra_results"] == ["q9"]
    assert d["per_query"][7] == {"name": "q8", "status": "missing", "t_m": None, "r_deg": None}


@pytest.mark.parametrize("angle, expected", [(179.0, 179.0), (181.0, 179.0), (180.0, 180.0),
                                             (359.0, 1.0), (-3.0, 3.0), (0.001, 0.001)])
def test_rotation_error_wraps(angle: float, expected: float) -> None:
    gt = {"q": _gt_pose(11)}
    m = evaluate([_ok("q", _perturbed(gt["q"], 0.0, angle, 12))], gt)
    assert m.errors[0].r_deg == pytest.approx(expected, abs=1e-6)


def test_threshold_order_and_boundary() -> None:
    gt = {"a": Pose.identity(), "b": Pose.identity()}
    res = [_ok("a", Pose(np.eye(3), [0.0, 0.0, -2.0])),  # centre (0,0,2): exactly 2 m, 0°
           _ok("b", Pose(np.eye(3), [0.0, 0.0, -6.0]))]
    m = evaluate(res, gt, thresholds=[(5, 10), (2, 5), (0.5, 2)])
    assert m.thresholds == ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
    assert m.recall == [0.0, 0.5, 0.5]  # 2 m counts as within 2 m (inclusive)
    with pytest.raises(ValueError, match="positive"):
        evaluate(res, gt, thresholds=[(0, 2)])
    with pytest.raises(ValueError, match="no ground-truth"):
        evaluate(res, {})


def _markdown_values(md: str) -> dict[str, str]:
    rows = [ln.strip("|").split("|") for ln in md.splitlines()[2:]]
    return {k.strip(): v.strip() for k, v in rows}


def _check_markdown_matches_json(m) -> None:
    j, md = m.to_json(), _markdown_values(m.to_markdown())
    recalls = [float(v.rstrip(" %")) / 100 for k, v in md.items() if k.startswith("recall")]
    assert recalls == pytest.approx(j["recall"], abs=1e-12)
    assert float(md[next(k for k in md if k.startswith("outliers"))].rstrip(" %")) / 100 == pytest.approx(j["outliers"])
    pairs = {"median t error (m)": "median_t_m", "median R error (°)": "median_r_deg",
             "RMSE t, within last (m)": "rmse_t_m", "RMSE R, within last (°)": "rmse_r_deg",
             "median t_init (s)": "t_init_s_median", "median t_refine (s)": "t_refine_s_median"}
    for label, key in pairs.items():
        if j[key] is None:
            assert md[label] in ("inf", "n/a")
        else:
            assert float(md[label]) == j[key]
    assert int(md["queries"]) == j["n_queries"] and int(md["no fix (incl. missing)"]) == j["n_no_fix"]


def test_markdown_matches_json() -> None:
    res, gt = _case()
    _check_markdown_matches_json(evaluate(res, gt))


def test_infinite_median_is_null() -> None:
    gt = {f"q{i}": _gt_pose(i) for i in range(4)}
    res = [_ok("q0", gt["q0"]), _ok("q1", _perturbed(gt["q1"], 1.0, 1.0, 1)),
           QueryResult(name="q2", status="no_fix", reason="x")]  # q3 missing: half have no fix
    m = evaluate(res, gt)
    j = m.to_json()
    assert j["median_t_m"] is None and j["median_r_deg"] is None  # (1.0 + inf) / 2
    assert j["rmse_t_m"] == round(math.sqrt(1.0 / 2), 3)
    assert j["t_init_s_median"] is None  # nothing timed
    md = _markdown_values(m.to_markdown())
    assert md["median t error (m)"] == "inf" and md["median t_init (s)"] == "n/a"
    _check_markdown_matches_json(m)
    # one fewer failure -> the median is finite again: sorted t 0, 1, inf -> 1
    assert evaluate(res, {k: gt[k] for k in ("q0", "q1", "q2")}).to_json()["median_t_m"] == 1.0


def test_funnel_summary_and_sentence() -> None:
    def r(name: str, **funnel) -> QueryResult:
        return QueryResult(name=name, status="no_fix", reason="x", funnel=funnel)

    res = [r("a", gt_in_topk_25m=True, gt_in_lfr_25m=True, gt_rank=1),
           r("b", gt_in_topk_25m=True, gt_in_lfr_25m=False, gt_rank=4),
           r("c", gt_in_topk_25m=False, gt_in_lfr_25m=False, gt_rank=9)]
    s = funnel_summary(res)
    assert list(s) == ["gt_in_topk_25m", "gt_in_lfr_25m", "gt_rank"]
    assert s["gt_in_topk_25m"] == {"fraction": 2 / 3, "n": 3}
    assert s["gt_in_lfr_25m"]["fraction"] == pytest.approx(1 / 3)
    assert s["gt_rank"]["median"] == 4.0 and s["gt_rank"]["mean"] == pytest.approx(14 / 3)
    text = funnel_sentence(s)
    assert "retrieval recall@k within 25 m is 0.67" in text and "LFr keeps 0.33 within 25 m" in text
    assert text.endswith("(n=3).")
    assert funnel_sentence(funnel_summary([])) == ""


# ---------------------------------------------------------------------------------- CLI
def _app() -> typer.Typer:
    app = typer.Typer()
    evaluate_cmd.register(app)

    @app.command("noop", hidden=True)  # keeps typer in multi-command mode, like meshloc.cli
    def _noop() -> None:
        pass

    return app


def _dataset(tmp_path: Path) -> tuple[Path, Path]:
    res, gt = _case()
    ds = tmp_path / "ds"
    ds.mkdir()
    # q1's GT is written with the negated quaternion: the same pose, so still zero error
    lines = []
    for name, p in gt.items():
        q = -p.qvec if name == "q1" else p.qvec
        lines.append(f"{name} " + " ".join(repr(float(v)) for v in (*q, *p.t)))
    (ds / "gt_poses.txt").write_text("# name qw qx qy qz tx ty tz\n" + "\n".join(lines) + "\n")
    out = tmp_path / "results"
    write_results(out, res)
    return ds, out


def test_cli_end_to_end(tmp_path: Path) -> None:
    ds, out = _dataset(tmp_path)
    run = CliRunner().invoke(_app(), ["evaluate", "--dataset", str(ds), "--results", str(out)])
    assert run.exit_code == 0, run.output
    j = json.loads((out / "metrics.json").read_text())
    assert list(j) == EXPECTED_KEYS
    assert j["recall"] == [0.25, 0.375, 0.5, 0.625] and j["n_no_fix"] == 2
    assert "| recall (0.5 m, 2°)" in run.output and "37.50 %" in run.output
    assert "1 result(s) without ground truth" in run.output

    js = tmp_path / "m.json"
    run = CliRunner().invoke(_app(), ["evaluate", "--dataset", str(ds), "--results", str(out),
                                      "--json", str(js), "--thresholds", "5,10;0.25,2"])
    assert run.exit_code == 0, run.output
    j = json.loads(js.read_text())
    assert j["thresholds"] == [[0.25, 2.0], [5.0, 10.0]] and j["recall"] == [0.25, 0.625]

    # a bare pose file from another tool: q7 (no_fix) is simply absent
    run = CliRunner().invoke(_app(), ["evaluate", "--dataset", str(ds), "--results", str(out / "poses.txt"),
                                      "--json", str(js)])
    assert run.exit_code == 0, run.output
    j = json.loads(js.read_text())
    assert j["recall"] == [0.25, 0.375, 0.5, 0.625] and j["t_init_s_median"] is None


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    ds, out = _dataset(tmp_path)
    (ds / "gt_poses.txt").unlink()
    run = CliRunner().invoke(_app(), ["evaluate", "--dataset", str(ds), "--results", str(out)])
    assert run.exit_code == 2
    msg = run.output.strip()
    assert len(msg.splitlines()) == 1 and re.search(r"gt_poses\.txt: missing", msg)

    (ds / "gt_poses.txt").write_text("q1 1 0 0 0 0 0\n")
    run = CliRunner().invoke(_app(), ["evaluate", "--dataset", str(ds), "--results", str(out)])
    assert run.exit_code == 2 and "gt_poses.txt:1: expected 8 columns" in run.output

    run = CliRunner().invoke(_app(), ["evaluate", "--dataset", str(ds), "--results", str(out),
                                      "--thresholds", "0.5;2,5"])
    assert run.exit_code == 2 and "metres,degrees" in run.output


def test_registered_in_meshloc_cli() -> None:
    import meshloc.cli

    assert "meshloc.commands.evaluate" in meshloc.cli.COMMAND_MODULES
