"""The ablation grid on a tiny generated, georeferenced scene.

The scene is the built-in example (textured ground and boxes) with a hand-made roads.osm;
the queries are rendered from it at poses a little off the map's views, with a photometric
change and noise, so that SIFT and ORB localize some of them. A colour-histogram stand-in
descriptor (registered here, no fit) keeps the map build to a few seconds.

Expectations are independent of the ablation code: table numbers against
:func:`meshloc.evaluation.metrics.evaluate` on each run's folder, the work counters against a spy on
the descriptor and renderer, marks against hand-made numbers, and the cached grid against
the same grid with sharing off.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from meshloc.evaluation.ablation import (
    AblationSpec, AblationTable, Column, TableRow, mark_best, row_values, run_ablation, select_queries,
    table_columns,
)
from meshloc.evaluation.metrics import evaluate
from meshloc.geometry.geo import GeoFrame
from meshloc.evaluation.funnel import funnel_sentence
from meshloc.localization.config import LocalizerConfig, config_from_preset
from meshloc.datasets.poses import read_poses
from meshloc.datasets.results import read_results
from meshloc.retrieval import DESCRIPTORS
from meshloc.retrieval.base import GlobalDescriptor

CRS = "EPSG:32635"
ORIGIN = (385000.0, 6672000.0, 12.0)
CAMERA = "PINHOLE 200 150 173.2 173.2 100 75"  # ~60 deg horizontal field of view
THIS_MODULE = __name__


class TinyHist(GlobalDescriptor):
    """Colour histograms of 2 x 2 cells (no fit): a crude but deterministic retrieval."""

    name = "ablation-test-hist"
    version = "1"
    requires_fit = False

    def __init__(self, bins: int = 8, input_size=(64, 48), batch_size: int = 16, device: str = "cpu") -> None:
        super().__init__(input_size, batch_size, device)
        self.bins = int(bins)
        self.dim = 3 * 4 * self.bins

    def options(self):
        return {"bins": self.bins, "input_size": list(self.input_size)}

    def _describe_batch(self, images: np.ndarray) -> np.ndarray:
        out = []
        for im in images:
            h, w = im.shape[:2]
            cells = [im[i * h // 2:(i + 1) * h // 2, j * w // 2:(j + 1) * w // 2] for i in range(2) for j in range(2)]
            out.append(np.concatenate([np.histogram(c[..., ch], self.bins, (0, 256))[0]
                                       for c in cells for ch in range(3)]).astype(np.float32))
        return np.sqrt(np.stack(out))


DESCRIPTORS.setdefault(TinyHist.name, TinyHist)

# Roads (local metres) in the free space between the example's boxes.
NODES = {1: (-18, -15), 2: (6, -15), 3: (18, -15), 4: (6, 18), 5: (-18, -2), 6: (6, -2)}
WAYS = {100: [1, 2, 3], 101: [2, 6, 4], 102: [5, 6]}
# (x, y, yaw, pitch) of the queries; the last one looks at the sky (an honest no_fix).
QUERY_POSES = [(-3.0, -14.5, -10.0, 2.0), (5.3, -9.0, 5.0, 0.0), (-6.0, -2.8, 40.0, 3.0),
               (14.0, -14.0, -25.0, 1.0), (12.0, -15.6, -30.0, 0.0), (0.0, -14.0, 0.0, 70.0)]


def write_osm(path: Path, frame: GeoFrame) -> None:
    lines = ["<?xml version='1.0' encoding='UTF-8'?>", '<osm version="0.6" generator="test">']
    for nid, (x, y) in NODES.items():
        lat, lon, _ = frame.local_to_wgs84(np.array([x, y, 0.0]))
        lines.append(f'  <node id="{nid}" version="1" lat="{lat:.10f}" lon="{lon:.10f}"/>')
    for wid, nds in WAYS.items():
        lines += [f'  <way id="{wid}" version="1">'] + [f'    <nd ref="{n}"/>' for n in nds]
        lines += ['    <tag k="highway" v="residential"/>', "  </way>"]
    path.write_text("\n".join(lines + ["</osm>"]) + "\n")


def make_tiny(root: Path) -> tuple[Path, Path]:
    """(dataset folder, map folder) of the tiny scene. Each query has its own focal length (and
    not the map's camera), as real queries do; so a render's (camera, pose) names its query."""
    import cv2

    import renderers
    from meshloc.geometry.camera import Camera
    from meshloc.datasets import DatasetInfo, Prior, Query, write_dataset
    from meshloc.synth.primitives import example_scene
    from meshloc.mapping import MapConfig, build_map
    from meshloc.meshes.io import save_scene
    from meshloc.geometry.pose import Pose
    from meshloc.geometry.scene import MeshScene

    ds = root / "tiny"
    (ds / "mesh").mkdir(parents=True)
    scene = MeshScene(example_scene(seed=3).parts, origin=np.array(ORIGIN), crs=CRS)
    save_scene(scene, ds / "mesh" / "scene.glb")
    frame = GeoFrame(CRS, np.array(ORIGIN))
    write_osm(ds / "roads.osm", frame)
    rng = np.random.default_rng(7)
    queries, gt, priors = [], {}, {}
    (root / "img").mkdir()
    with renderers.create("embree", scene) as r:
        for k, (x, y, yaw, pitch) in enumerate(QUERY_POSES):
            name = f"q{k}.png"
            cam = Camera.from_fov(220, 165, 56.0 + 2 * k)
            pose = Pose.from_yaw_pitch(np.array([x, y, 1.7]), yaw, pitch)
            rgb = r.render(cam, pose).rgb.astype(np.float64)
            rgb = 255 * (rgb / 255) ** 0.85 * 0.95 + rng.normal(0, 3, rgb.shape)  # exposure + noise
            cv2.imwrite(str(root / "img" / name), cv2.cvtColor(np.clip(rgb, 0, 255).astype(np.uint8), cv2.COLOR_RGB2BGR))
            queries.append(Query(name, cam, root / "img" / name))
            gt[name] = pose
            priors[name] = Prior.from_local(name, [x + rng.normal(0, 2), y + rng.normal(0, 2), 1.7], frame, h_acc_m=3.0)
    info = DatasetInfo(name="ablation-test", kind="outdoor", crs=CRS, origin=ORIGIN, mesh=("mesh/scene.glb",),
                       roads="roads.osm")
    write_dataset(ds, info, queries, gt, priors)
    cfg = MapConfig(spacing=3.0, yaws=8, camera=CAMERA, descriptor=TinyHist.name, chunk_size=64,
                    plugins=(THIS_MODULE,))
    build_map(ds, root / "map", cfg, progress=False)
    return ds, root / "map"


def tiny_base() -> LocalizerConfig:
    return config_from_preset("city", max_keypoints=512, lfr_min_matches=8, snnr_retrieve=30,
                              refine={"min_inliers": 12, "max_reproj_px": 2.0})


def tiny_spec(**kw) -> AblationSpec:
    args = dict(strategies=("gfr", "gfr-snnr-lfr"), matchers=("sift", "orb"), base=tiny_base())
    args.update(kw)
    return AblationSpec(**args)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    return make_tiny(tmp_path_factory.mktemp("abl"))


DESCRIBE_DELAY_S = 0.02  # the spies make describing and rendering measurably slow ...
RENDER_DELAY_S = 0.03  # ... so that a run that got them from a cache must have been charged for them (more
# than its own matching: 10 LFr candidates, 0.3 s)


class Spies:
    """Logs of the work actually done: describe calls, renders (camera, pose), extractions."""

    def __init__(self) -> None:
        self.describe: list[int] = []
        self.renders: list[tuple] = []
        self.extracts: list[tuple[str, bytes]] = []

    def install(self, mp: pytest.MonkeyPatch) -> None:
        import renderers
        from meshloc import features
        from meshloc.evaluation.ablation import content_key

        spies, real_create, real_features = self, renderers.create, features.create

        def describe(desc, images):
            time.sleep(DESCRIBE_DELAY_S)
            spies.describe.append(len(images))
            return GlobalDescriptor.describe(desc, images)

        class SpyRenderer:
            def __init__(self, inner) -> None:
                self.inner = inner

            def render(self, camera, pose):
                time.sleep(RENDER_DELAY_S)
                spies.renders.append((camera.to_colmap(), pose.R.round(9).tobytes(), pose.t.round(9).tobytes()))
                return self.inner.render(camera, pose)

            def __getattr__(self, name):
                return getattr(self.inner, name)

        def create_matcher(name, *a, **kw):
            m = real_features(name, *a, **kw)
            inner = m.extract

            def extract(image, mask=None):
                spies.extracts.append((name, content_key(image)))
                return inner(image, mask)

            m.extract = extract
            return m

        mp.setattr(TinyHist, "describe", describe)
        mp.setattr(renderers, "create", lambda *a, **kw: SpyRenderer(real_create(*a, **kw)))
        mp.setattr(features, "create", create_matcher)


@pytest.fixture(scope="module")
def grids(tiny, tmp_path_factory):
    """The 2 x 2 grid with shared work and again without, each with its spies."""
    ds, map_dir = tiny
    out = tmp_path_factory.mktemp("grid")
    runs = {}
    for cache in (True, False):
        spies = Spies()
        with pytest.MonkeyPatch.context() as mp:
            spies.install(mp)
            res = run_ablation(map_dir, ds, out / f"cache_{cache}", tiny_spec(cache=cache), progress=False,
                               report=False, log=lambda s: None)
        runs[cache] = (res, out / f"cache_{cache}", spies)
    return runs


@pytest.fixture(scope="module")
def grid(grids):
    return grids[True]


# ---------------------------------------------------------------------------- the grid
def test_grid_shape_and_files(grid):
    res, out, _ = grid
    for f in ("table.md", "table.csv", "table.json"):
        assert (out / f).is_file()
    j = json.loads((out / "table.json").read_text())
    assert [(r["init"], r["matcher"]) for r in j["rows"]] == [
        ("gfr", "sift"), ("gfr", "orb"), ("gfr-snnr-lfr", "sift"), ("gfr-snnr-lfr", "orb")]
    keys = [c["key"] for c in j["columns"]]
    assert keys == ["recall_0.5m_2deg", "recall_2m_5deg", "recall_5m_10deg", "wrong_fixes", "outliers", "median_t_m",
                    "median_r_deg", "rmse_t_m", "rmse_r_deg", "t_init_s_median", "t_refine_s_median"]
    rows = list(csv.DictReader(io.StringIO((out / "table.csv").read_text())))
    assert len(rows) == 4 and list(rows[0])[:5] == ["init", "matcher", "run", "n_queries", "n_no_fix"]
    assert list(rows[0])[5:] == keys + ["best_in_init", "best_overall"]
    md = (out / "table.md").read_text().splitlines()
    assert md[0].count("|") == 2 + len(keys) + 1
    assert [ln.split("|")[1:3] for ln in md[2:6]] == [[" gfr ", " sift "], [" gfr ", " orb "],
                                                      [" gfr-snnr-lfr ", " sift "], [" gfr-snnr-lfr ", " orb "]]
    for r in j["rows"]:
        folder = out / r["run"]
        assert (folder / "results.csv").is_file() and (folder / "poses.txt").is_file()
        assert [x.name for x in read_results(folder)] == res.names == [f"q{k}.png" for k in range(6)]
    # the scene is easy enough that most queries succeed; the sky query has no honest answer
    assert all(sum(r.status == "ok" for r in o.results) >= 3 for o in res.runs)
    assert all(o.results[-1].status == "no_fix" for o in res.runs)
    # funnel flags come with every retrieval run; the prior filter's only with gfr-snnr-lfr
    for r in j["rows"]:
        assert r["funnel"]["gt_in_topk_25m"]["n"] == 6
        assert ("gt_in_prior_25m" in r["funnel"]) == (r["init"] == "gfr-snnr-lfr")


def test_table_json_equals_evaluate_on_each_folder(grid):
    _, out, _ = grid
    j = json.loads((out / "table.json").read_text())
    gt = read_poses(Path(j["dataset"]) / "gt_poses.txt")
    csv_rows = list(csv.DictReader(io.StringIO((out / "table.csv").read_text())))
    for r, c in zip(j["rows"], csv_rows):
        m = evaluate(read_results(out / r["run"]), gt, [(0.5, 2), (2, 5), (5, 10)]).to_json()
        assert r["metrics"] == m
        assert json.loads((out / r["run"] / "metrics.json").read_text()) == m
        # CSV: the same numbers (a null median is infinite, a null RMSE empty)
        assert [float(c[k]) for k in ("recall_0.5m_2deg", "recall_2m_5deg", "recall_5m_10deg")] == m["recall"]
        assert float(c["outliers"]) == m["outliers"] and float(c["wrong_fixes"]) == m["wrong_fixes"]
        for k in ("median_t_m", "median_r_deg"):
            assert c[k] == ("inf" if m[k] is None else repr(m[k]))
        for k in ("rmse_t_m", "rmse_r_deg", "t_init_s_median", "t_refine_s_median"):
            assert c[k] == ("" if m[k] is None else repr(m[k]))


def test_shared_work_is_done_once(grids):
    (res, _, cached), (_, _, plain) = grids[True], grids[False]
    n = len(res.names)
    # four runs retrieve; with sharing each query image is described once, without it four times
    assert cached.describe == [1] * n and plain.describe == [1] * (4 * n)
    # every render (LFr candidate views and refinement renders) is made once, and it is the
    # same set of renders the unshared grid makes, some of them several times
    assert len(cached.renders) == len(set(cached.renders))
    assert set(cached.renders) == set(plain.renders) and len(plain.renders) > len(cached.renders)
    # the query image's features: once per query and matcher (twice per matcher without sharing)
    import cv2

    from meshloc.evaluation.ablation import content_key

    ds = Path(json.loads((grids[True][1] / "table.json").read_text())["dataset"])
    qkeys = {content_key(cv2.cvtColor(cv2.imread(str(ds / "queries" / name)), cv2.COLOR_BGR2RGB))
             for name in res.names}
    for matcher in ("sift", "orb"):
        got = Counter(k for m, k in cached.extracts if m == matcher and k in qkeys)
        assert got == Counter({k: 1 for k in qkeys})
        assert Counter(k for m, k in plain.extracts if m == matcher and k in qkeys) == Counter({k: 2 for k in qkeys})
    assert set(cached.extracts) == set(plain.extracts) and len(plain.extracts) > len(cached.extracts)


def test_cached_grid_equals_uncached(grids):
    (res, _, _), (plain, _, _) = grids[True], grids[False]
    assert plain.work_hits == {} and sum(res.work_hits.values()) > 0
    for a, b in zip(res.runs, plain.runs):
        assert a.spec.key == b.spec.key
        for x, y in zip(a.results, b.results):
            assert (x.name, x.status, x.reason, x.n_inliers, x.n_matches, x.init_view_id, x.funnel) == \
                   (y.name, y.status, y.reason, y.n_inliers, y.n_matches, y.init_view_id, y.funnel)
            assert (x.pose is None) == (y.pose is None)
            if x.pose is not None:
                assert np.allclose(x.pose.R, y.pose.R) and np.allclose(x.pose.t, y.pose.t)
        assert a.metrics.to_json()["recall"] == b.metrics.to_json()["recall"]


def test_cache_hits_are_charged_as_standalone_time(grid):
    res, _, _ = grid
    for o in res.runs:
        for r in o.results[:-1]:  # the sky query: its render shows nothing, yet it was made
            # describe ran once per query, yet every run is charged for it (the spy sleeps 20 ms)
            assert r.times["describe"] >= DESCRIBE_DELAY_S and r.t_init_s >= DESCRIBE_DELAY_S
            if r.t_refine_s is not None:
                assert r.times["render"] >= RENDER_DELAY_S and r.t_refine_s >= RENDER_DELAY_S
        if o.spec.config.strategy == "gfr-snnr-lfr":
            # a run's first query has seen none of its LFr candidates: each was rendered for it or
            # charged to it (later queries pay only for candidates their own run has not seen yet)
            first = o.results[0]
            assert first.funnel["n_candidates"] >= 5
            assert first.times["lfr"] >= first.funnel["n_candidates"] * RENDER_DELAY_S


def test_cli_ablate(tiny, tmp_path):
    from typer.testing import CliRunner

    from meshloc.cli import app

    ds, map_dir = tiny
    out = tmp_path / "cli"
    r = CliRunner().invoke(app, ["ablate", "--map", str(map_dir), "--dataset", str(ds), "--out", str(out),
                                 "--strategies", "gfr-snnr-lfr", "--matchers", "orb", "--queries", "3", "--oracle",
                                 "--min-inliers", "12", "--max-keypoints", "512", "--no-report", "--quiet"])
    assert r.exit_code == 0, r.output
    j = json.loads((out / "table.json").read_text())
    assert [(x["init"], x["matcher"], x["oracle"]) for x in j["rows"]] == [("gfr-snnr-lfr", "orb", False),
                                                                          ("oracle", "orb", True)]
    assert j["queries"] == ["q0.png", "q2.png", "q5.png"]  # evenly spread over the six
    assert "| gfr-snnr-lfr | orb |" in r.output and "| oracle | orb |" in r.output
    bad = CliRunner().invoke(app, ["ablate", "--map", str(map_dir), "--dataset", str(ds), "--out", str(out),
                                   "--strategies", "gfr,nope", "--quiet"])
    assert bad.exit_code == 2 and "unknown strategy 'nope'" in bad.output


# ---------------------------------------------------------------------------- pure parts
def test_spec_rows_order_and_settings():
    spec = AblationSpec(strategies=("gfr", "gfr-snnr-lfr"), matchers=("sift", "orb"), oracle=True, iterations_row=3,
                        base=config_from_preset("city", top_k=7, refine={"min_inliers": 20}))
    runs = spec.runs()
    assert [(r.init, r.matcher) for r in runs] == [
        ("gfr", "sift"), ("gfr", "orb"), ("gfr-snnr-lfr", "sift"), ("gfr-snnr-lfr", "orb"),
        ("gfr-snnr-lfr (3 it.)", "sift"), ("gfr-snnr-lfr (3 it.)", "orb"), ("oracle", "sift"), ("oracle", "orb")]
    assert [r.key for r in runs][4:6] == ["gfr-snnr-lfr-it3__sift", "gfr-snnr-lfr-it3__orb"]
    assert [r.config.refine.iterations for r in runs] == [1, 1, 1, 1, 3, 3, 1, 1]
    assert all(r.config.refine.min_inliers == 20 and r.config.matcher == r.matcher for r in runs)
    assert [r.retrieval_k for r in runs] == [7, 7, 50, 50, 50, 50, None, None]
    # plain rows with 2 rounds say so, and an iterations row of the same rounds would duplicate them
    two = AblationSpec(strategies=("gfr",), matchers=("orb",), oracle=True, base=LocalizerConfig().with_refine(iterations=2)).runs()
    assert [(r.init, r.key, r.config.refine.iterations) for r in two] == [
        ("gfr (2 it.)", "gfr-it2__orb", 2), ("oracle (2 it.)", "oracle-it2__orb", 2)]
    with pytest.raises(Exception, match="share the folder gfr-it2__orb"):
        AblationSpec(strategies=("gfr",), matchers=("orb",), iterations_row=2, base=LocalizerConfig().with_refine(iterations=2)).runs()
    with pytest.raises(Exception, match="unknown strategy"):
        AblationSpec(strategies=("gfr", "sfm"))
    with pytest.raises(Exception, match="listed twice"):
        AblationSpec(matchers=("sift", "sift"))


def test_cli_default_strategies_are_the_library_defaults():
    from meshloc.evaluation.ablation import DEFAULT_STRATEGIES
    from meshloc.commands.ablate import DEFAULT_STRATEGIES as CLI_DEFAULT

    assert tuple(CLI_DEFAULT.split(",")) == DEFAULT_STRATEGIES


def test_select_queries():
    names = [f"n{i}" for i in range(10)]
    assert select_queries(names, 4) == ["n0", "n3", "n6", "n9"]
    assert select_queries(names, 1) == ["n0"]
    assert select_queries(names, 10) == names == select_queries(names, None) == select_queries(names, 99)


def _metrics(recall, outliers, me_t, me_r, rmse_t, rmse_r, t_in, t_ref, wrong=0):
    return {"n_queries": 10, "n_no_fix": 1, "thresholds": [[0.5, 2.0], [2.0, 5.0], [5.0, 10.0]], "recall": recall,
            "wrong_fixes": wrong, "outliers": outliers, "median_t_m": me_t, "median_r_deg": me_r, "rmse_t_m": rmse_t, "rmse_r_deg": rmse_r,
            "t_init_s_median": t_in, "t_refine_s_median": t_ref}


def hand_table() -> AblationTable:
    #                      recall (3)          outl  ME t    ME R  RMSE t RMSE R  t_in    t_ref
    ms = [_metrics([0.5, 0.7, 0.8], 0.2, None, None, None, 1.0, 0.004, 0.5),   # A sift
          _metrics([0.6, 0.7, 0.8], 0.2, 0.123, 2.0, None, 2.0, 0.0049, 0.6),  # A orb
          _metrics([0.6, 0.9, 0.9], 0.1, 0.1234, 1.0, None, 0.5, 0.3, 0.4),    # B sift
          _metrics([0.2, 0.3, 0.5], 0.5, None, 3.0, None, 0.7, 0.2, 0.9),      # B orb
          _metrics([0.9, 1.0, 1.0], 0.0, 0.01, 0.1, 0.1, 0.1, 0.0, 0.1)]       # oracle (excluded overall)
    inits = ["A", "A", "B", "B", "oracle"]
    rows = tuple(TableRow(i, m, f"runs/{i}__{m}", i == "oracle", met, {}, None)
                 for i, m, met in zip(inits, ["sift", "orb", "sift", "orb", "sift"], ms))
    return AblationTable(((0.5, 2.0), (2.0, 5.0), (5.0, 10.0)), rows)


def test_mark_best_on_hand_made_numbers():
    t = hand_table()
    in_g, over = t.marks()
    r05, r2, r5 = "recall_0.5m_2deg", "recall_2m_5deg", "recall_5m_10deg"
    # overall (oracle excluded): recall@0.5 tie of A/orb and B/sift at 60.0; 2 m and 5 m: B/sift;
    # outliers: B/sift; ME t 0.123 and 0.1234 both show 0.12 (tie); ME R: B/sift (A/sift's is inf);
    # RMSE t undefined everywhere but the oracle: no mark; RMSE R: B/sift; t_in 0.004 and 0.0049
    # both show 0.00; t_ref: B/sift
    assert over[0] == {"t_init_s_median"}
    assert over[1] == {r05, "median_t_m", "t_init_s_median"}
    assert over[2] == {r05, r2, r5, "outliers", "median_t_m", "median_r_deg", "rmse_r_deg", "t_refine_s_median"}
    assert over[3] == set() and over[4] == set()
    # within A: recall@0.5 A/orb; 2 m / 5 m / outliers / t_in tie -> nobody; ME t and ME R: A/orb
    # (inf is never best); RMSE R and t_ref: A/sift
    assert in_g[0] == {"rmse_r_deg", "t_refine_s_median"}
    assert in_g[1] == {r05, "median_t_m", "median_r_deg"}
    # within B: B/sift everywhere except RMSE R (0.5 vs 0.7: B/sift too) and t_in (B/orb is faster)
    assert in_g[2] == {r05, r2, r5, "outliers", "median_t_m", "median_r_deg", "rmse_r_deg", "t_refine_s_median"}
    assert in_g[3] == {"t_init_s_median"}
    assert in_g[4] == set()  # a group of one row compares with nobody
    # the same marks in every format
    md = t.to_markdown().splitlines()
    assert md[3].split(" | ")[2:5] == ["**<u>60.0</u>**", "70.0", "80.0"]  # A orb
    assert md[4].split(" | ")[2:4] == ["**<u>60.0</u>**", "**<u>90.0</u>**"]  # B sift
    assert " inf " in md[2] and md[2].split(" | ")[9] == "n/a"  # a null median is infinite, a null RMSE n/a
    rows = list(csv.DictReader(io.StringIO(t.to_csv())))
    assert rows[1]["best_in_init"] == f"{r05};median_t_m;median_r_deg" and rows[1]["best_overall"] == f"{r05};median_t_m;t_init_s_median"
    assert rows[0]["median_t_m"] == "inf" and rows[0]["rmse_t_m"] == ""
    j = t.to_json()
    assert [set(r["best_overall"]) for r in j["rows"]] == over and [set(r["best_in_init"]) for r in j["rows"]] == in_g
    assert t.headline() == 2  # B/sift: best recall at the last threshold among non-oracle rows


def test_mark_best_rules():
    cols = [Column("x", "x", True, 1), Column("y", "y", False, 2)]
    vals = [{"x": 1.0, "y": 0.5}, {"x": 1.0, "y": math.inf}, {"x": None, "y": 0.5}]
    in_g, over = mark_best(vals, cols, ["g", "g", "g"])
    # x: the two defined values tie -> row 2 (undefined) is not among them, so they are best
    assert over == [{"x", "y"}, {"x"}, {"y"}] and in_g == over
    in_g, over = mark_best(vals[:2], cols, ["g", "h"], [False, True])
    assert over == [set(), set()] and in_g == [set(), set()]  # one row left overall; groups of one
    with pytest.raises(ValueError):
        mark_best(vals, cols, ["g"])


def test_row_values_and_columns():
    cols = table_columns([(0.5, 2), (5, 10)])
    assert [c.key for c in cols][:2] == ["recall_0.5m_2deg", "recall_5m_10deg"]
    v = row_values(_metrics([0.25, 0.75], 0.25, None, 1.5, None, None, 0.1, 0.2) | {"thresholds": [[0.5, 2], [5, 10]]},
                   cols)
    assert v["recall_0.5m_2deg"] == 0.25 and math.isinf(v["median_t_m"]) and v["rmse_t_m"] is None
    assert cols[0].format(0.25) == "25.0" and cols[4].format(math.inf) == "inf" and cols[6].format(None) == "n/a"


def test_wrong_fixes_column_sits_next_to_recall_and_counts():
    """The wrong-fix count of each row (ok answers beyond the last threshold) in every format."""
    ms = [_metrics([0.5, 0.7, 0.8], 0.2, 0.1, 1.0, 0.2, 1.0, 0.1, 0.5, wrong=2),
          _metrics([0.5, 0.7, 0.7], 0.3, 0.1, 1.0, 0.2, 1.0, 0.1, 0.5, wrong=0)]
    t = AblationTable(((0.5, 2.0), (2.0, 5.0), (5.0, 10.0)),
                      tuple(TableRow("A", m, f"runs/A__{m}", False, met, {}, None) for m, met in zip(("x", "y"), ms)))
    keys = [c.key for c in t.columns]
    assert keys[2:5] == ["recall_5m_10deg", "wrong_fixes", "outliers"]
    head, _, a, b = t.to_markdown().splitlines()[:4]
    assert head.split(" | ")[5] == "Wrong"
    assert a.split(" | ")[5] == "2" and b.split(" | ")[5] == "**<u>0</u>**"  # fewer is better
    rows = list(csv.DictReader(io.StringIO(t.to_csv())))
    assert [r["wrong_fixes"] for r in rows] == ["2.0", "0.0"]
    assert "wrong: ok answers beyond (5 m, 10°)" in t.caption()
    # metrics written before the column existed leave it undefined, not an error
    old = {k: v for k, v in ms[0].items() if k != "wrong_fixes"}
    assert row_values(old, t.columns)["wrong_fixes"] is None


def test_funnel_sentence_of_a_run():
    spec = AblationSpec(strategies=("gfr-snnr-lfr", "gfr"), matchers=("orb",))
    snnr, gfr = spec.runs()
    summary = {"gt_in_topk_25m": {"fraction": 0.62, "n": 50}, "gt_in_prior_25m": {"fraction": 0.6, "n": 50},
               "gt_chosen_25m": {"fraction": 0.58, "n": 50}}
    assert funnel_sentence(summary, snnr.funnel_run(0.5, (5.0, 10.0))) == (
        "retrieval recall@50 within 25 m is 0.62; the prior filter keeps 0.60; LFr keeps 0.58; "
        "refinement localizes 0.50 within (5 m, 10°)")
    assert funnel_sentence({"gt_in_topk_25m": {"fraction": 0.4, "n": 3}, "gt_chosen_25m": {"fraction": 0.2, "n": 3}},
                           gfr.funnel_run(None, (5.0, 10.0))) == ("retrieval recall@10 within 25 m is 0.40; the top-1 view is "
                                                   "within 25 m for 0.20")


def test_dask_grid_equals_single_process(tiny, tmp_path):
    ds, map_dir = tiny
    spec = tiny_spec(strategies=("gfr-snnr-lfr",), matchers=("orb",), n_queries=4)
    one = run_ablation(map_dir, ds, tmp_path / "one", spec, progress=False, report=False, log=lambda s: None)
    two = run_ablation(map_dir, ds, tmp_path / "two", spec, progress=False, report=False, log=lambda s: None,
                       workers=2)
    assert one.table.to_json()["rows"][0]["metrics"]["recall"] == two.table.to_json()["rows"][0]["metrics"]["recall"]
    for a, b in zip(one.runs[0].results, two.runs[0].results):
        assert (a.name, a.status, a.reason, a.n_inliers, a.init_view_id) == (b.name, b.status, b.reason, b.n_inliers,
                                                                             b.init_view_id)
    assert (tmp_path / "one/runs/gfr-snnr-lfr__orb/poses.txt").read_text() == \
           (tmp_path / "two/runs/gfr-snnr-lfr__orb/poses.txt").read_text()


def test_an_interrupted_grid_resumes_to_the_same_table_and_a_bug_costs_one_cell(tiny, tmp_path, monkeypatch):
    from meshloc.errors import Interrupted
    from meshloc.localization import localizer as localizer_mod

    ds, map_dir = tiny
    spec = tiny_spec(strategies=("gfr-snnr-lfr", "gfr"), matchers=("orb",), n_queries=4)
    quiet = dict(progress=False, report=False, log=lambda s: None)
    whole = run_ablation(map_dir, ds, tmp_path / "whole", spec, **quiet)
    names = whole.names
    real_run = localizer_mod.Localizer.run
    calls = []

    def interrupted_on_the_third_query(self, pkg, times=None):
        calls.append(pkg.name)
        if pkg.name == names[2]:
            raise KeyboardInterrupt
        return real_run(self, pkg, times)

    monkeypatch.setattr(localizer_mod.Localizer, "run", interrupted_on_the_third_query)
    out = tmp_path / "cut"
    with pytest.raises(Interrupted, match="2 of 4 queries finished"):
        run_ablation(map_dir, ds, out, spec, **quiet)
    assert not (out / "table.json").exists()  # no table of half the queries
    assert len((out / ".journal.jsonl").read_text().splitlines()) == 1 + 2
    monkeypatch.setattr(localizer_mod.Localizer, "run", real_run)
    resumed = run_ablation(map_dir, ds, out, spec, **quiet, resume=True)
    def untimed(res):  # the table without its timing columns, nor their "best" marks (they differ run to run)
        return [{**row, "metrics": {k: v for k, v in row["metrics"].items() if not k.startswith("t_")},
                 **{b: [k for k in row[b] if not k.startswith("t_")] for b in ("best_in_init", "best_overall")}}
                for row in res.table.to_json()["rows"]]

    for a, b in zip(untimed(resumed), untimed(whole)):
        diff = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
        diff.update({f"metrics.{k}": (a["metrics"][k], b["metrics"].get(k)) for k in a["metrics"]
                     if a["metrics"][k] != b["metrics"].get(k)})
        assert not diff, diff
    for key in ("gfr-snnr-lfr__orb", "gfr__orb"):
        assert (out / "runs" / key / "poses.txt").read_text() == (tmp_path / "whole/runs" / key / "poses.txt").read_text()
    assert not (out / ".journal.jsonl").exists() and not (out / ".journal-images").exists()

    def broken_in_gfr(self, pkg, times=None):
        if self.config.strategy == "gfr" and pkg.name == names[1]:
            raise KeyError("missing thing")
        return real_run(self, pkg, times)

    monkeypatch.setattr(localizer_mod.Localizer, "run", broken_in_gfr)
    bug = run_ablation(map_dir, ds, tmp_path / "bug", spec, **quiet)
    by_run = {o.spec.key: {r.name: r for r in o.results} for o in bug.runs}
    ref = {o.spec.key: {r.name: r for r in o.results} for o in whole.runs}
    assert by_run["gfr__orb"][names[1]].reason == "internal error: KeyError: 'missing thing'"
    for key, rows in by_run.items():  # every other cell is as before
        for n, r in rows.items():
            if (key, n) != ("gfr__orb", names[1]):
                assert (r.status, r.reason, r.n_inliers) == (ref[key][n].status, ref[key][n].reason, ref[key][n].n_inliers)
    log = (tmp_path / "bug" / "errors.log").read_text()
    assert f"--- query {names[1]} run gfr__orb" in log and "KeyError" in log
