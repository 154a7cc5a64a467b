"""Results folder: poses.txt + results.csv, round trip, validation, atomic writes."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from meshloc.errors import InputError
from meshloc.geometry.pose import Pose
from meshloc.datasets.results import (
    QueryResult, load_results, read_results, results_from_poses, write_results,
)


def _pose(seed: int) -> Pose:
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    return Pose(R, rng.uniform(-500, 500, size=3))


def _sample() -> list[QueryResult]:
    return [
        QueryResult(
            name="seq1/img_001.jpg", status="ok", pose=_pose(1), n_inliers=np.int64(143), n_matches=512,
            init_view_id=np.int32(77), init_pose=_pose(2), init_prior_dist_m=3.25,
            lat=24.681234567891, lon=121.1234567891, alt=87.5, heading_deg=271.0,
            t_init_s=0.1 + 0.2, t_refine_s=np.float32(1.5),
            times={"describe": 0.01, "retrieve": 0.002, "lfr": 0.3},
            funnel={"gt_in_topk_10m": np.bool_(True), "gt_rank": 3, "gt_dist_m": 1.75},
        ),
        QueryResult(
            name="seq1/img_002.jpg", status="no_fix", reason="only 7 inliers, need 20, after re-render",
            n_inliers=7, n_matches=40, init_view_id=12, init_pose=_pose(3),
            t_init_s=0.25, t_refine_s=0.75,
            times={"describe": 0.02, "render": 0.4},  # 'render' only here: columns are a union
            funnel={"gt_in_topk_10m": False},
        ),
        QueryResult(name="img,3.jpg", status="ok", pose=_pose(4)),  # comma: CSV quoting
    ]


def _assert_pose_close(a: Pose | None, b: Pose | None) -> None:
    assert (a is None) == (b is None)
    if a is not None:
        np.testing.assert_allclose(a.R, b.R, atol=1e-9)
        np.testing.assert_allclose(a.t, b.t, atol=1e-6)  # pose file keeps 10 significant digits


def _assert_same(a: QueryResult, b: QueryResult) -> None:
    for f in ("name", "status", "reason", "n_inliers", "n_matches", "init_view_id", "init_prior_dist_m",
              "lat", "lon", "alt", "heading_deg", "t_init_s", "t_refine_s"):
        assert getattr(a, f) == getattr(b, f), f
        assert type(getattr(a, f)) is type(getattr(b, f)), f
    assert a.times == b.times
    assert a.funnel == b.funnel
    assert [type(v) for v in a.funnel.values()] == [type(v) for v in b.funnel.values()]
    _assert_pose_close(a.pose, b.pose)
    _assert_pose_close(a.init_pose, b.init_pose)


def test_round_trip(tmp_path: Path) -> None:
    res = _sample()
    write_results(tmp_path, res)
    back = read_results(tmp_path)
    assert [r.name for r in back] == [r.name for r in res]
    for a, b in zip(res, back):
        _assert_same(a, b)
    # numpy scalars were normalised to Python types (so the CSV says 143, not np.int64(143))
    assert type(back[0].n_inliers) is int and back[0].funnel["gt_in_topk_10m"] is True
    assert back[0].t_init_s == 0.1 + 0.2  # repr keeps every bit
    assert load_results(tmp_path)[1].reason == res[1].reason


def test_files_layout(tmp_path: Path) -> None:
    res = _sample()
    write_results(tmp_path, res)
    # poses.txt: only the ok queries, visuallocalization.net order qw qx qy qz tx ty tz
    lines = (tmp_path / "poses.txt").read_text().splitlines()
    assert [ln.split()[0] for ln in lines] == ["seq1/img_001.jpg", "img,3.jpg"]
    tok = lines[0].split()
    q = np.array([float(v) for v in tok[1:5]])
    R_from_file = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()  # scipy is xyzw
    np.testing.assert_allclose(R_from_file, res[0].pose.R, atol=1e-9)
    np.testing.assert_allclose([float(v) for v in tok[5:]], res[0].pose.t, rtol=1e-9)

    with open(tmp_path / "results.csv", newline="") as f:
        rows = list(csv.reader(f))
    header = rows[0]
    assert header[:13] == ["name", "status", "reason", "n_inliers", "n_matches", "init_view_id",
                           "init_prior_dist_m", "lat", "lon", "alt", "heading_deg", "t_init_s", "t_refine_s"]
    assert header[13:18] == ["confidence", "std_x_m", "std_y_m", "std_z_m", "std_rot_deg"]
    assert header[18:25] == ["init_qw", "init_qx", "init_qy", "init_qz", "init_tx", "init_ty", "init_tz"]
    assert header[25:] == ["t_describe_s", "t_retrieve_s", "t_lfr_s", "t_render_s",
                           "funnel_gt_in_topk_10m", "funnel_gt_rank", "funnel_gt_dist_m"]
    r0, r1, r2 = (dict(zip(header, r)) for r in rows[1:])
    assert r0["status"] == "ok" and r0["reason"] == "" and r0["n_inliers"] == "143"
    assert r0["funnel_gt_in_topk_10m"] == "true" and r0["t_render_s"] == ""
    assert r1["status"] == "no_fix" and r1["t_retrieve_s"] == "" and r1["funnel_gt_rank"] == ""
    assert r2["name"] == "img,3.jpg" and r2["init_qw"] == "" and r2["t_init_s"] == ""
    # the init pose in the CSV is the retrieved view's, not the estimate
    init_q = np.array([float(r1[c]) for c in ("init_qw", "init_qx", "init_qy", "init_qz")])
    np.testing.assert_allclose(Rotation.from_quat(np.roll(init_q, -1)).as_matrix(), _pose(3).R, atol=1e-12)


def test_extra_columns_written_and_ignored(tmp_path: Path) -> None:
    res = _sample()
    write_results(tmp_path, res, extra_columns={"gt_err_m": {"seq1/img_001.jpg": 0.5}})
    with open(tmp_path / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["gt_err_m"] for r in rows] == ["0.5", "", ""]
    assert len(read_results(tmp_path)) == 3
    with pytest.raises(ValueError, match="clashes"):
        write_results(tmp_path, res, extra_columns={"t_lfr_s": {}})


@pytest.mark.parametrize("kwargs, match", [
    (dict(status="ok"), "requires a pose"),
    (dict(status="ok", pose=Pose.identity(), reason="low inliers"), "must not carry"),
    (dict(status="no_fix", reason="x", pose=Pose.identity()), "must not carry a pose"),
    (dict(status="no_fix"), "requires a reason"),
    (dict(status="maybe", reason="x"), "status"),
    (dict(status="no_fix", reason="x", n_inliers=-1), "n_inliers"),
    (dict(status="no_fix", reason="x", t_init_s=math.nan), "t_init_s"),
    (dict(status="no_fix", reason="x", times={"init": 1.0}), "stage"),
    (dict(status="no_fix", reason="x", funnel={"k": "yes"}), "funnel"),
])
def test_invariants(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        QueryResult(name="q.jpg", **kwargs)


def test_name_without_whitespace() -> None:
    with pytest.raises(ValueError, match="whitespace"):
        QueryResult(name="a b.jpg", status="no_fix", reason="x")


def _write_bad(tmp_path: Path, edit) -> Path:
    write_results(tmp_path, _sample())
    p = tmp_path / "results.csv"
    lines = p.read_text().splitlines()
    edit(lines)
    p.write_text("\n".join(lines) + "\n")
    return p


def test_read_errors_name_file_and_line(tmp_path: Path) -> None:
    p = _write_bad(tmp_path, lambda L: L.__setitem__(2, L[2].replace(",7,40,", ",seven,40,")))
    with pytest.raises(InputError, match=r"results\.csv:3: column n_inliers"):
        read_results(tmp_path)

    p = _write_bad(tmp_path, lambda L: L.__setitem__(2, L[2] + ",extra"))
    with pytest.raises(InputError, match=r"results\.csv:3: expected \d+ columns"):
        read_results(tmp_path)

    p = _write_bad(tmp_path, lambda L: L.append(L[2]))
    with pytest.raises(InputError, match=r"results\.csv:5: duplicate query .*line 3"):
        read_results(tmp_path)

    p = _write_bad(tmp_path, lambda L: L.__setitem__(2, L[2].replace(",no_fix,", ",ok,")))
    with pytest.raises(InputError, match=r"results\.csv:3: .*'ok' but poses\.txt has no pose"):
        read_results(tmp_path)
    assert p.exists()


def test_read_rejects_pose_without_row(tmp_path: Path) -> None:
    write_results(tmp_path, _sample())
    with open(tmp_path / "poses.txt", "a") as f:
        f.write(Pose.identity().to_line("ghost.jpg") + "\n")
    with pytest.raises(InputError, match=r"poses\.txt:3: pose for 'ghost.jpg' has no row"):
        read_results(tmp_path)


def test_read_missing_folder_or_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not a folder"):
        read_results(tmp_path / "nope")
    with pytest.raises(InputError, match=r"results\.csv: missing"):
        read_results(tmp_path)


def test_failed_write_keeps_previous_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    old = _sample()[:1]
    write_results(tmp_path, old)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    real_write_text = Path.write_text
    calls = []

    def half_then_fail(self: Path, data: str, *args, **kwargs):
        calls.append(self.name)
        if len(calls) == 2:  # the second file: write a partial temp file, then the disk "fails"
            real_write_text(self, data[: len(data) // 2], *args, **kwargs)
            raise OSError(28, "No space left on device")
        return real_write_text(self, data, *args, **kwargs)

    monkeypatch.setattr(Path, "write_text", half_then_fail)
    with pytest.raises(OSError, match="No space"):
        write_results(tmp_path, _sample())
    monkeypatch.undo()
    assert len(calls) == 2
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before  # neither file replaced, no temp files left behind
    assert [r.name for r in read_results(tmp_path)] == ["seq1/img_001.jpg"]

    # invalid input is refused before anything is touched
    dup = _sample() + _sample()[:1]
    with pytest.raises(ValueError, match="duplicate"):
        write_results(tmp_path, dup)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_results_from_pose_file(tmp_path: Path) -> None:
    p = tmp_path / "other_tool.txt"
    p.write_text(_pose(5).to_line("a.jpg") + "\n" + _pose(6).to_line("b.jpg") + "\n")
    res = results_from_poses(p)
    assert [(r.name, r.status, r.t_init_s) for r in res] == [("a.jpg", "ok", None), ("b.jpg", "ok", None)]
    _assert_pose_close(res[1].pose, _pose(6))
    assert [r.name for r in load_results(p)] == ["a.jpg", "b.jpg"]
    with pytest.raises(InputError, match="does not exist"):
        load_results(tmp_path / "missing.txt")


def test_float_columns_use_the_shared_number_parser(tmp_path: Path) -> None:
    p = _write_bad(tmp_path, lambda L: L.__setitem__(1, L[1].replace(",3.25,", ",inf,")))
    assert ",inf," in p.read_text()
    with pytest.raises(InputError, match=r"results\.csv:2: column init_prior_dist_m: value is 'inf'; values must be finite"):
        read_results(tmp_path)
    _write_bad(tmp_path, lambda L: L.__setitem__(1, L[1].replace(",3.25,", ",3.2.5,")))
    with pytest.raises(InputError, match=r"results\.csv:2: column init_prior_dist_m: non-numeric value '3\.2\.5'$"):
        read_results(tmp_path)


def test_reads_a_csv_with_byte_order_mark(tmp_path: Path) -> None:
    res = _sample()
    write_results(tmp_path, res)
    p = tmp_path / "results.csv"
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())  # as spreadsheet programs save UTF-8
    back = read_results(tmp_path)
    assert [r.name for r in back] == [r.name for r in res]
    for a, b in zip(res, back):
        _assert_same(a, b)


def test_journal_round_trips_results_and_survives_a_cut_last_line(tmp_path):
    from meshloc.datasets.results import ResultJournal, result_from_json, result_to_json

    pose = Pose.from_yaw_pitch([1.0, 2.0, 3.0], 30.0, -5.0)
    rs = [QueryResult("a.jpg", "ok", pose=pose, n_inliers=40, confidence=0.93, std_x_m=0.02, times={"pnp": 0.01},
                      funnel={"gt_in_topk_10m": True}),
          QueryResult("b.jpg", "no_fix", reason="too few inliers: 3 < 30", init_pose=pose, init_view_id=7)]
    j = ResultJournal(tmp_path, key="k1")
    j.start(fresh=True)
    for r in rs:
        j.append(r.name, result_to_json(r))
    j.close()
    with open(j.path, "a") as f:
        f.write('{"name": "c.jpg", "sta')  # killed while writing the third row
    back = ResultJournal(tmp_path, key="k1").read()
    assert list(back) == ["a.jpg", "b.jpg"]
    for r in rs:
        b = result_from_json({k: v for k, v in back[r.name].items() if k != "name"} | {"name": r.name})
        assert (b.status, b.reason, b.n_inliers, b.init_view_id, b.confidence, b.times, b.funnel) == \
               (r.status, r.reason, r.n_inliers, r.init_view_id, r.confidence, r.times, r.funnel)
        for p, q in ((b.pose, r.pose), (b.init_pose, r.init_pose)):
            assert (p is None) == (q is None) and (p is None or np.allclose(p.matrix, q.matrix))
    # resuming cuts the broken row off, so the next row starts a line of its own
    again = ResultJournal(tmp_path, key="k1")
    again.start(fresh=False)
    again.append("c.jpg", result_to_json(QueryResult("c.jpg", "no_fix", reason="pnp failed")))
    again.close()
    assert list(ResultJournal(tmp_path, key="k1").read()) == ["a.jpg", "b.jpg", "c.jpg"]
    with pytest.raises(InputError, match="other settings"):
        ResultJournal(tmp_path, key="k2").read()
