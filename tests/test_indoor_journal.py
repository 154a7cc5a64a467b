"""`meshloc indoor eval` loses nothing finished: the per-query journal, --resume, SIGINT/SIGTERM,
internal errors as one query's no_fix, and a resume with other settings refused.

The tour is test_zind's two-room synthetic tour with its panoramas replaced by renders of its
own label-coloured mesh (plus a camera's appearance change), so the queries localize for real;
label texture, a 1 m grid of 128 px panoramas and no refinement keep each run to seconds.
"""

from __future__ import annotations

import csv
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from test_zind import synthetic_tour  # noqa: E402  (tests/ is on sys.path under pytest)

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()
EVAL_ARGS = ["--folds", "2", "--crops", "2", "--texture", "labels", "--spacing", "1.0", "--width", "128",
             "--top-k", "4", "--refine", "none"]
N_QUERIES = 6  # 3 panoramas x 2 crops; the seeded split puts 2 panoramas (4 crops) in fold 0


@pytest.fixture(scope="module")
def tour(tmp_path_factory) -> Path:
    import cv2

    import renderers
    from meshloc.datasets.zind import load_zind_tour
    from meshloc.geometry.camera import Camera
    from meshloc.synth.street import appearance_change

    root = synthetic_tour(tmp_path_factory.mktemp("zind") / "000")
    floor = load_zind_tour(root)[0]
    cam = Camera.equirectangular(256)
    with renderers.create("embree", floor.scene) as r:
        for k, p in enumerate(floor.panos):
            rgb = appearance_change(r.render(cam, p.pose).rgb, k)
            cv2.imwrite(str(p.image_path), np.ascontiguousarray(rgb[..., ::-1]))
    return root


def _eval(tour: Path, out: Path, *extra: str):
    from meshloc.cli import app

    return runner.invoke(app, ["indoor", "eval", "--zind", str(tour), "--out", str(out), *EVAL_ARGS, *extra])


@pytest.fixture(scope="module")
def reference(tour, tmp_path_factory) -> Path:
    """The whole evaluation in one go."""
    out = tmp_path_factory.mktemp("whole") / "eval"
    res = _eval(tour, out)
    assert res.exit_code == 0, res.output
    assert not (out / ".journal.jsonl").exists() and not (out / "errors.log").exists()
    assert json.loads((out / "report.json").read_text())["n_queries"] == N_QUERIES
    return out


def _untimed(obj):
    """report.json without the fields that measure time (they differ run to run)."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items()
                if not (k.endswith("_s") or "_s_" in k or k in ("qps", "seconds", "stage_seconds_per_query"))}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def _comparable(out: Path, qps_column: bool = True) -> tuple[dict, str, str]:
    """report.json and report.md without timings, per_query.csv as it is."""
    md = []
    for line in (out / "report.md").read_text().splitlines():
        if line.startswith("Mean seconds"):
            continue
        if qps_column and line.startswith(("| retrieval |", "| rerank |", "| refine |", "| stage |", "|---")):
            line = line.rsplit("|", 2)[0] + "|"  # the QPS column
        md.append(line)
    return _untimed(json.loads((out / "report.json").read_text())), "\n".join(md), (out / "per_query.csv").read_text()


def _rows(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in csv.DictReader(io.StringIO((out / "per_query.csv").read_text()))}


def test_an_interrupt_keeps_the_finished_queries_and_resume_skips_the_finished_fold(tour, reference, tmp_path,
                                                                                   monkeypatch):
    from meshloc.evaluation import indoor as indoor_mod
    from meshloc.indoor.localize import IndoorLocalizer

    real_localize, real_build = IndoorLocalizer.localize, indoor_mod.build_database
    calls, builds = [], []

    def stop_at_the_fifth(self, *a, **k):
        calls.append(k.get("name"))
        if len(calls) == 5:  # fold 0's four crops are done, fold 1 has started
            raise KeyboardInterrupt
        return real_localize(self, *a, **k)

    def counted_build(*a, **k):
        builds.append(1)
        return real_build(*a, **k)

    monkeypatch.setattr(IndoorLocalizer, "localize", stop_at_the_fifth)
    monkeypatch.setattr(indoor_mod, "build_database", counted_build)
    out = tmp_path / "eval"
    res = _eval(tour, out)
    assert res.exit_code == 130, res.output
    said = [line for line in res.output.splitlines() if line.startswith("interrupted:")]
    assert len(said) == 1 and f"4 of {N_QUERIES} queries finished" in said[0] and "--resume" in said[0], res.output
    journal = out / ".journal.jsonl"
    assert journal.is_file() and not (out / "report.json").exists()
    assert len(journal.read_text().splitlines()) == 1 + 2 + 4  # key, two fold builds, four queries

    monkeypatch.setattr(IndoorLocalizer, "localize", lambda self, *a, **k: calls.append(k.get("name")) or
                        real_localize(self, *a, **k))
    calls.clear()
    builds.clear()
    res = _eval(tour, out, "--resume")
    assert res.exit_code == 0, res.output
    assert len(calls) == 2 and len(builds) == 1  # fold 0 came from the journal: neither rebuilt nor redone
    assert _comparable(out) == _comparable(reference)
    assert not journal.exists()


def test_a_resume_with_other_settings_is_refused_in_one_line(tour, tmp_path, monkeypatch):
    from meshloc.indoor.localize import IndoorLocalizer

    real = IndoorLocalizer.localize
    calls = []

    def stop_at_the_second(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(IndoorLocalizer, "localize", stop_at_the_second)
    out = tmp_path / "eval"
    assert _eval(tour, out).exit_code == 130
    res = _eval(tour, out, "--resume", "--seed", "3")
    assert res.exit_code == 2
    lines = [line for line in res.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"error: {out / '.journal.jsonl'}: ") and \
        "other settings" in lines[0], res.output
    assert len((out / ".journal.jsonl").read_text().splitlines()) == 1 + 1 + 1  # untouched


def test_an_internal_error_costs_one_query_and_its_traceback_goes_to_errors_log(tour, reference, tmp_path,
                                                                               monkeypatch):
    from meshloc.indoor.localize import IndoorLocalizer

    ref = _rows(reference)
    broken = list(ref)[2]
    real = IndoorLocalizer.localize

    def broken_on_one(self, *a, **k):
        if k.get("name") == broken:
            raise ZeroDivisionError("a bug\nover two lines")
        return real(self, *a, **k)

    monkeypatch.setattr(IndoorLocalizer, "localize", broken_on_one)
    out = tmp_path / "eval"
    res = _eval(tour, out)
    assert res.exit_code == 0, res.output
    rows = _rows(out)
    assert list(rows) == list(ref)
    bad = rows[broken]
    assert (bad["status"], bad["reason"]) == ("no_fix", "internal error: ZeroDivisionError: a bug over two lines")
    assert all(bad[f"{s}_status"] == "no_fix" for s in ("retrieval", "rerank", "refine"))
    assert all(rows[n] == ref[n] for n in ref if n != broken)  # the others as in a run without the bug
    log = (out / "errors.log").read_text()
    assert f"--- query {broken}\n" in log and "Traceback" in log and "ZeroDivisionError: a bug" in log
    assert log.count("--- query") == 1
    report = json.loads((out / "report.json").read_text())
    assert report["stages"]["refine"]["all"]["n_no_fix"] >= 1 and report["n_queries"] == N_QUERIES


def test_the_panorama_protocol_resumes_to_the_same_files(tour, tmp_path, monkeypatch):
    from meshloc.errors import Interrupted
    from meshloc.evaluation.indoor import IndoorEvalConfig
    from meshloc.evaluation.panoramas import PanoramaEvalConfig, run_panorama_eval
    from meshloc.panoramic import pose as pose_module
    from meshloc.panoramic.pose import PanoramaPose, PanoramicLocalizer
    from meshloc.retrieval.strip import StripSpec

    config = IndoorEvalConfig(folds=2, texture="labels")
    pcfg = PanoramaEvalConfig(width=256, spacing=1.0, matcher="orb", top_k=4, retrieve=8,
                              strip=StripSpec(width=256, elev_min_deg=-45.0, elev_max_deg=45.0))
    quiet = {"log": lambda s: None}

    def at_the_candidate(views, candidate, db_pose, *a, **k):  # the label-coloured tour has no keypoints to match
        return PanoramaPose(db_pose, None, candidate.db_id)

    monkeypatch.setattr(pose_module, "estimate_pose", at_the_candidate)  # so every query meets the render check
    run_panorama_eval(tour, tmp_path / "whole", config, pcfg, **quiet)
    real, calls = PanoramicLocalizer.localize, []

    def stop_at_the_second(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(PanoramicLocalizer, "localize", stop_at_the_second)
    out = tmp_path / "eval"
    with pytest.raises(Interrupted, match="1 of 3 queries finished"):
        run_panorama_eval(tour, out, config, pcfg, **quiet)
    journaled = [json.loads(line)["record"] for line in (out / ".journal.jsonl").read_text().splitlines()
                 if '"record"' in line]
    assert len(journaled) == 1 and journaled[0]["check"]["score"] is not None  # read back on resume
    monkeypatch.setattr(PanoramicLocalizer, "localize", real)
    report = run_panorama_eval(tour, out, config, pcfg, resume=True, **quiet)
    assert report["n_queries"] == 3 and "wrong_fixes" in report and "rejected_by_check" in report
    rows = list(csv.DictReader(io.StringIO((out / "per_query.csv").read_text())))
    assert all(r["check_score"] for r in rows)
    assert _comparable(out, qps_column=False) == _comparable(tmp_path / "whole", qps_column=False)
    assert not (out / ".journal.jsonl").exists()


# The CLI in a child process whose third localization waits (for the test's SIGTERM): the signal
# arrives mid-query, at a known point, however fast the machine is.
CHILD = """
import sys, time
from meshloc.indoor.localize import IndoorLocalizer
real, calls = IndoorLocalizer.localize, []
def waiting_on_the_third(self, *a, **k):
    calls.append(1)
    if len(calls) == 3:
        time.sleep(600)
    return real(self, *a, **k)
IndoorLocalizer.localize = waiting_on_the_third
from meshloc.cli import app
sys.argv[0] = "meshloc"
app()
"""


def test_sigterm_mid_eval_exits_130_and_resume_gives_the_same_files(tour, reference, tmp_path):
    out = tmp_path / "eval"
    journal = out / ".journal.jsonl"
    cmd = [sys.executable, "-c", CHILD, "indoor", "eval", "--zind", str(tour), "--out", str(out), *EVAL_ARGS]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYOPENGL_PLATFORM": "egl"})
    try:
        deadline = time.monotonic() + 300  # a guard against a hung child, not a measurement
        while time.monotonic() < deadline and proc.poll() is None:
            if journal.is_file() and len(journal.read_text().splitlines()) >= 4:  # key, fold 0, two queries
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.communicate()[0]
        proc.send_signal(signal.SIGTERM)
        output = proc.communicate(timeout=120)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, output
    said = [line for line in output.splitlines() if line.startswith("interrupted:")]
    assert len(said) == 1 and f"2 of {N_QUERIES} queries finished" in said[0], output
    assert "Traceback" not in output
    assert len(journal.read_text().splitlines()) == 4

    res = _eval(tour, out, "--resume")
    assert res.exit_code == 0, res.output
    assert _comparable(out) == _comparable(reference)
    assert not journal.exists()


def test_indoor_build_stores_local_views_when_asked(tour, tmp_path):
    from meshloc.cli import app
    from meshloc.indoor.database import PanoDatabase

    res = runner.invoke(app, ["indoor", "build", str(tour), "--out", str(tmp_path / "db"), "--spacing", "1.0",
                              "--width", "128", "--bands", "8", "--local-views", "2"])
    assert res.exit_code == 0, res.output
    db = PanoDatabase.load(tmp_path / "db")
    assert db.config.local is not None and db.config.local.yaws == 2
    assert db.local_descriptors.shape == (2 * len(db), db.config.local.max_keypoints, 64)
    assert np.abs(db.local_descriptors.astype(np.float32)).sum(axis=(1, 2)).max() > 0  # features were stored
    res = runner.invoke(app, ["indoor", "build", str(tour), "--out", str(tmp_path / "plain"), "--spacing", "1.0",
                              "--width", "128", "--bands", "8"])
    assert res.exit_code == 0, res.output
    assert PanoDatabase.load(tmp_path / "plain").local_descriptors is None
