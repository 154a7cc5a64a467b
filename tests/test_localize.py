"""The outdoor localizer: refinement, strategies, honest no_fix, results folder, CLI.

The world is the built-in example scene (textured ground and boxes), georeferenced, with a
map built by :func:`meshloc.mapping.build_map` on an 8 m grid (320x240 views, 8 yaws). Queries
are rendered from the same scene a little off mapped views (up to 0.8 m, 8 deg yaw, 3 deg
pitch) with a photometric change (gamma, gain, noise); priors are the true centres plus 2 m
Gaussian noise. Accuracy is measured against the rendering poses, which the localizer never
sees. "Far" queries look at the sky, or at the scene from 30-40 m up where no map view is.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from meshloc.geometry.camera import Camera
from meshloc.errors import InputError, MeshlocError
from meshloc.geometry.geo import GeoFrame
from meshloc.localization.refine import RefineConfig, refine_pose
from meshloc.localization.strategies import (
    STRATEGIES, LfrScore, best_lfr, snn_candidates, snn_rerank, verified_count, views_near, yaw_difference_deg,
)
from meshloc.evaluation.viz import viz_file_name
from meshloc.localization.config import PRESETS, LocalizerConfig, config_from_preset
from meshloc.localization.localizer import Localizer
from meshloc.localization.query import LocalizationError, QueryPackage
from meshloc.localization.run import localize_dataset
from meshloc.util.torch_helpers import torch_threads
from meshloc.geometry.pose import Pose
from meshloc.datasets.results import read_results

CRS = "EPSG:32633"
ORIGIN = (391000.0, 5820000.0, 34.0)
CAMERA = "PINHOLE 320 240 277.13 277.13 160 120"  # ~60 deg horizontal field of view
DESCRIPTOR = "vlad-xfeat"
DESCRIPTOR_OPTIONS = {"input_size": [320, 240], "n_clusters": 16, "pca_dim": 64}  # small: a short fit
FAR = {  # name: (centre, yaw, pitch)
    "far_sky.png": ((0.0, -15.0, 1.6), 0.0, 75.0),
    "far_top.png": ((0.0, 0.0, 40.0), 0.0, -70.0),
    "far_side.png": ((-25.0, 0.0, 30.0), 90.0, -45.0),
}
N_NEAR = 8
BASE = dict(threads=1, max_keypoints=1024)  # one torch thread: much faster on shared cores

runner = CliRunner()


def appearance(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A real-vs-rendered gap: another gamma and gain, sensor noise."""
    out = 255 * (rgb.astype(np.float64) / 255) ** 0.85 * 0.95 + rng.normal(0, 3, rgb.shape)
    return np.clip(out, 0, 255).astype(np.uint8)


def save_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_world_dataset(root: Path, queries: list, gt: dict, priors: dict) -> Path:
    from meshloc.datasets import DatasetInfo, write_dataset
    from meshloc.synth.primitives import example_scene
    from meshloc.meshes.io import save_scene
    from meshloc.geometry.scene import MeshScene

    (root / "mesh").mkdir(parents=True, exist_ok=True)
    scene = MeshScene(example_scene().parts, origin=np.array(ORIGIN), crs=CRS)
    save_scene(scene, root / "mesh" / "scene.glb")
    info = DatasetInfo(name="localize-test", kind="outdoor", crs=CRS, origin=ORIGIN, mesh=("mesh/scene.glb",))
    write_dataset(root, info, queries, gt, priors)
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(dataset folder, map folder, {name: (image, gt pose, prior xyz or None)})."""
    import renderers
    from meshloc.datasets import Prior, Query
    from meshloc.mapping import MapConfig, MapFolder, build_map

    root = tmp_path_factory.mktemp("loc")
    ds = write_world_dataset(root / "ds", [], {}, {})
    cfg = MapConfig(sampler="grid", grid_spacing=8.0, yaws=8, camera=CAMERA, descriptor=DESCRIPTOR,
                    descriptor_options=DESCRIPTOR_OPTIONS, keep_renders=True, chunk_size=64, fit_views=48)
    build_map(ds, root / "map", cfg, progress=False)
    m = MapFolder.load(root / "map")
    cam = Camera.from_colmap(CAMERA)
    frame = GeoFrame(CRS, np.array(ORIGIN))
    rng = np.random.default_rng(3)
    data: dict[str, tuple[np.ndarray, Pose, np.ndarray | None]] = {}
    with renderers.create("embree", m.load_scene()) as r:
        order = rng.permutation(m.n_views)
        for i in order:  # views that see buildings nearby, perturbed
            if sum(n.startswith("near") for n in data) == N_NEAR:
                break
            ren = r.render(cam, m.view_pose(int(i)))
            if ren.mask.mean() < 0.8 or not 4.0 < np.median(ren.depth[ren.mask]) < 20.0:
                continue  # sees the sky, or only a wall at arm's length
            v = m.views.iloc[int(i)]
            c = np.array([v.x, v.y, v.z]) + np.r_[rng.uniform(-0.8, 0.8, 2), rng.uniform(-0.15, 0.15)]
            pose = Pose.from_yaw_pitch(c, v.yaw + rng.uniform(-8, 8), rng.uniform(-3, 3))
            data[f"near{len(data)}.png"] = (appearance(r.render(cam, pose).rgb, rng), pose,
                                            c + np.r_[rng.normal(0, 2.0, 2), 0.0])
        for name, (c, yaw, pitch) in FAR.items():
            pose = Pose.from_yaw_pitch(np.array(c), yaw, pitch)
            data[name] = (appearance(r.render(cam, pose).rgb, rng), pose, np.array(c))
    assert sum(n.startswith("near") for n in data) == N_NEAR
    queries, gt, priors = [], {}, {}
    for name, (img, pose, prior) in data.items():
        save_rgb(root / "img" / name, img)
        queries.append(Query(name, cam, root / "img" / name))
        gt[name] = pose
        priors[name] = Prior.from_local(name, prior, frame, h_acc_m=2.0)
    from meshloc.datasets import read_info, write_dataset

    write_dataset(ds, read_info(ds / "dataset.json"), queries, gt, priors)  # the mesh stays as mapped
    return ds, root / "map", data


@pytest.fixture(scope="module")
def map_folder(world):
    from meshloc.mapping import MapFolder

    return MapFolder.load(world[1])


def near_names(data) -> list[str]:
    return [n for n in data if n.startswith("near")]


def within(pose: Pose | None, gt: Pose, m: float, deg: float) -> bool:
    if pose is None:
        return False
    dt, dr = pose.error(gt)
    return dt <= m and dr <= deg


# ------------------------------------------------------------------------------ refinement
@pytest.fixture(scope="module")
def example():
    import renderers
    from meshloc.synth.primitives import example_scene

    with renderers.create("embree", example_scene()) as r:
        yield r


@pytest.mark.parametrize("matcher", ["sift", "xfeat-lighterglue"])
def test_refinement_recovers_the_rendering_pose(example, matcher):
    """Query rendered at P, initialised 0.5 m / 3 deg off: refines to < 5 cm / 0.5 deg."""
    from meshloc import features

    cam = Camera.from_fov(640, 480, 60)
    truth = Pose.from_yaw_pitch([0.0, -15.0, 1.6], 5.0, 0.0)
    img = appearance(example.render(cam, truth).rgb, np.random.default_rng(0))
    init = Pose.from_center(Pose.from_yaw_pitch([0, 0, 0], 7.5, 1.5).R, truth.center + [0.3, 0.35, 0.15])
    dt0, dr0 = init.error(truth)
    assert 0.45 < dt0 < 0.55 and 2.5 < dr0 < 3.5
    m = features.create(matcher, max_size=1000)
    with torch_threads(1):
        ref = refine_pose(img, cam, init, example, m, RefineConfig(iterations=2))
    assert ref.reason is None and ref.pose is not None
    dt, dr = ref.pose.error(truth)
    assert dt < 0.05 and dr < 0.5, (dt, dr)
    assert len(ref.rounds) == 2 and ref.n_inliers >= 30
    assert ref.rounds[1].render_pose is ref.rounds[0].pnp.pose  # the second round renders at the first estimate
    assert set(ref.times) >= {"render", "match", "lift", "pnp"}


def test_refinement_at_half_render_resolution_scales_the_threshold(example):
    """A render at half the query size: matches are still in query pixels, threshold doubles."""
    from meshloc import features
    from meshloc.localization.refine import query_pixel_scale, render_camera_for

    cam = Camera.from_fov(480, 360, 60)
    rc = render_camera_for(cam, 0.5)
    assert rc.size == (240, 180) and rc.fx == pytest.approx(cam.fx / 2)
    assert query_pixel_scale(cam, rc, 1000) == pytest.approx(2.0)
    assert query_pixel_scale(Camera.from_fov(2000, 1500, 60), Camera.from_fov(2000, 1500, 60), 1000) == 2.0
    truth = Pose.from_yaw_pitch([0.0, -15.0, 1.6], 5.0, 0.0)
    img = appearance(example.render(cam, truth).rgb, np.random.default_rng(1))
    init = Pose.from_center(Pose.from_yaw_pitch([0, 0, 0], 7.0, 1.0).R, truth.center + [0.3, 0.3, 0.1])
    ref = refine_pose(img, cam, init, example, features.create("sift"), RefineConfig(render_scale=0.5, iterations=2))
    assert ref.threshold_px == pytest.approx(2 * RefineConfig().threshold_px)
    assert ref.best.render.rgb.shape[:2] == (180, 240)
    assert ref.pose is not None and within(ref.pose, truth, 0.1, 0.5)


def test_refinement_gives_no_fix_for_an_empty_render_and_a_wrong_gravity(example):
    from meshloc import features

    cam = Camera.from_fov(320, 240, 60)
    truth = Pose.from_yaw_pitch([0.0, -15.0, 1.6], 5.0, 0.0)
    img = example.render(cam, truth).rgb
    m = features.create("sift")
    sky = refine_pose(img, cam, Pose.from_yaw_pitch([0.0, -15.0, 1.6], 5.0, 80.0), example, m)
    assert sky.pose is None and sky.reason.startswith("too few matches")
    # gravity: world down in the camera frame is R @ (0, 0, -1); tilted by 20 deg it must fail
    down = truth.R @ np.array([0.0, 0.0, -1.0])
    ok = refine_pose(img, cam, truth, example, m, gravity=down)
    assert ok.pose is not None and ok.best.gravity_err_deg < 1.0
    a = np.radians(20.0)
    axis = np.cross(down, [1.0, 0.0, 0.0])
    axis /= np.linalg.norm(axis)
    tilted = down * np.cos(a) + np.cross(axis, down) * np.sin(a)
    assert np.degrees(np.arccos(np.clip(tilted @ down, -1, 1))) == pytest.approx(20.0)
    bad = refine_pose(img, cam, truth, example, m, gravity=tilted)
    assert bad.pose is None and bad.reason.startswith("gravity mismatch")


def test_first_renderer_renders_the_first_round_only(example):
    from meshloc import features

    class Spy:  # counts the renders it makes (``blank``: an empty view, as a render showing nothing)
        def __init__(self, blank=False):
            self.calls, self.blank = 0, blank

        def render(self, camera, pose):
            self.calls += 1
            res = example.render(camera, pose)
            if self.blank:
                res.mask[:] = False
            return res

    cam = Camera.from_fov(320, 240, 60)
    truth = Pose.from_yaw_pitch([0.0, -15.0, 1.6], 5.0, 0.0)
    img = example.render(cam, truth).rgb
    init = Pose.from_center(truth.R, truth.center + [0.2, 0.1, 0.0])
    m = features.create("sift")
    first, later = Spy(), Spy()
    ref = refine_pose(img, cam, init, later, m, RefineConfig(iterations=3), first_renderer=first)
    assert ref.pose is not None and within(ref.pose, truth, 0.1, 0.5)
    assert (first.calls, later.calls) == (1, 2)
    blank = Spy(blank=True)
    ref = refine_pose(img, cam, init, later, m, RefineConfig(iterations=3), first_renderer=blank)
    assert ref.pose is None and "shows no geometry" in ref.reason and blank.calls == 1


# ------------------------------------------------------------------------------ strategy pieces
def test_snn_widens_until_views_are_found():
    pts = np.array([[0.0, 0.0], [7.0, 0.0], [0.0, 15.0], [100.0, 0.0]])

    def radius(xy, r):
        d = np.linalg.norm(pts - xy, axis=1)
        ids = np.flatnonzero(d <= r)
        return ids[np.argsort(d[ids])]

    ids, r = snn_candidates(radius, np.array([0.5, 0.0]), (5, 10, 20))
    assert r == 5 and ids.tolist() == [0]
    ids, r = snn_candidates(radius, np.array([3.5, 9.0]), (5, 10, 20))
    assert r == 10 and sorted(ids.tolist()) == [0, 1, 2]
    ids, r = snn_candidates(radius, np.array([60.0, 0.0]), (5, 10, 20))
    assert r is None and len(ids) == 0
    ids, _ = snn_candidates(radius, np.array([3.5, 9.0]), (5, 10, 20), max_candidates=2)
    assert len(ids) == 2


def test_snn_rerank_keeps_the_nearest_in_retrieval_order_on_ties():
    xy = np.array([[0.0, 0.0], [0.0, 0.0], [3.0, 0.0], [1.0, 0.0], [80.0, 0.0]])
    out = snn_rerank(np.array([4, 2, 1, 0, 3, -1]), xy, np.array([0.0, 0.0]), keep=3, max_dist=50.0)
    assert out.tolist() == [1, 0, 3]  # 1 before 0: retrieval order among equal distances
    assert snn_rerank(np.array([4]), xy, np.array([0.0, 0.0]), keep=3, max_dist=50.0).tolist() == []


def test_best_lfr_prefers_verified_then_raw_then_rank():
    s = [LfrScore(5, 40, 20), LfrScore(6, 50, 30), LfrScore(7, 60, 30), LfrScore(8, 60, 30)]
    assert best_lfr(s).view_id == 7
    assert best_lfr([]) is None


def test_verified_count_counts_epipolar_inliers():
    rng = np.random.default_rng(0)
    cam = Camera.from_fov(640, 480, 60)
    X = rng.uniform([-5, -3, 8], [5, 3, 20], (150, 3))
    p0 = Pose.identity()
    p1 = Pose.from_center(cv2.Rodrigues(np.array([0.02, 0.14, 0.01]))[0], [1.0, 0.2, 0.1])
    u0, _ = cam.project(p0.transform(X))
    u1, _ = cam.project(p1.transform(X))
    n_out = 50
    u1[:n_out] = rng.uniform([0, 0], [640, 480], (n_out, 2))  # wrong matches
    n = verified_count(u0, u1, 1.0)
    assert 95 <= n <= 110  # 100 true matches (a random pair may fall within 1 px of its line)
    assert verified_count(u0[:5], u1[:5], 1.0) == 0


def test_funnel_helpers():
    assert yaw_difference_deg(350, 10) == pytest.approx(20)
    assert yaw_difference_deg(0, 180) == pytest.approx(180)
    xyz = np.array([[0.0, 0, 0], [20, 0, 0]])
    yaw = np.array([0.0, 90.0])
    assert views_near(xyz, yaw, np.array([0, 1]), np.array([5.0, 0, 0]), 30.0, 10, 45)
    assert not views_near(xyz, yaw, np.array([0]), np.array([5.0, 0, 0]), 60.0, 10, 45)
    assert not views_near(xyz, yaw, np.array([1]), np.array([5.0, 0, 0]), 90.0, 10, 45)


def test_config_validation_and_cli_lists():
    from meshloc.commands.localize import SOLVER_NAMES, STRATEGY_NAMES
    from meshloc.geometry.pnp import GRAVITY_SOLVERS, SOLVERS

    assert tuple(STRATEGY_NAMES) == STRATEGIES
    # the outdoor CLI offers every solver that runs without a measured gravity
    assert set(SOLVER_NAMES) == set(SOLVERS) - GRAVITY_SOLVERS
    for bad in (dict(strategy="nope"), dict(top_k=0), dict(snn_radii=(10, 5)), dict(refine={"min_inliers": 3}),
                dict(refine={"iterations": 0}), dict(refine={"solver": "x"}), dict(threads=0), dict(nope=1),
                dict(refine={"nope": 1}), dict(lfr_confirm=0), dict(snnr_keep=0)):
        with pytest.raises(MeshlocError):
            config_from_preset("city", **bad)
    from meshloc.commands.localize import preset_config

    c = preset_config("city", {"snnr_keep": 20, "lfr_confirm": 2, "lfr_cheap": False})  # --snnr-keep/--lfr-confirm/--lfr-full
    assert (c.snnr_keep, c.lfr_confirm, c.lfr_cheap) == (20, 2, False)
    c = preset_config("city", {"snnr_keep": None, "lfr_confirm": None, "lfr_cheap": None})
    assert (c.snnr_keep, c.lfr_confirm, c.lfr_cheap) == (10, 3, True)  # the defaults lfr_curve.py chose


def test_presets_are_plain_dicts_that_build_configs():
    import json

    for name, preset in PRESETS.items():
        json.dumps(preset)  # printable, storable
        cfg = config_from_preset(name)
        assert cfg.to_dict() == preset  # the dict says everything the config holds
    assert config_from_preset("city") == LocalizerConfig()
    cfg = config_from_preset("city", matcher="sift", refine={"iterations": 3})
    assert (cfg.matcher, cfg.refine.iterations, cfg.refine.min_inliers) == ("sift", 3, PRESETS["city"]["refine"]["min_inliers"])
    assert PRESETS["city"]["refine"]["iterations"] == 1  # overrides never change the preset itself


# ------------------------------------------------------------------------------ end to end
def test_gfr_snnr_lfr_xfeat_lighterglue_localizes_most_and_never_the_far_ones(world, map_folder, tmp_path):
    ds, _, data = world
    out = tmp_path / "res"
    with Localizer.from_map(map_folder, LocalizerConfig(strategy="gfr-snnr-lfr", matcher="xfeat-lighterglue", **BASE)) as loc:
        results = localize_dataset(loc, ds, out, progress=False)
    by = {r.name: r for r in results}
    assert set(by) == set(data)
    near = near_names(data)
    good = [n for n in near if within(by[n].pose, data[n][1], 0.5, 2.0)]
    assert len(good) >= 0.75 * len(near), {n: (by[n].status, by[n].reason) for n in near}
    for n in FAR:
        assert by[n].status == "no_fix", (n, by[n].n_inliers)
    frame = GeoFrame(CRS, np.array(ORIGIN))
    for r in results:
        assert r.init_pose is not None or r.reason.startswith("no candidates")
        if r.status == "ok":
            assert r.n_inliers >= LocalizerConfig().refine.min_inliers
            # the estimate is refined, not the map view's pose
            assert r.pose.error(r.init_pose)[0] > 1e-3
            assert r.pose.error(map_folder.view_pose(r.init_view_id))[0] > 1e-3
            lat, lon, alt = frame.local_to_wgs84(r.pose.center)
            assert (r.lat, r.lon, r.alt) == pytest.approx((lat, lon, alt), abs=1e-9)
            assert r.heading_deg == pytest.approx(frame.yaw_to_heading(r.pose.yaw_pitch_roll[0], r.pose.center))
            prior = data[r.name][2]
            view_xy = map_folder.xyz[r.init_view_id, :2]
            assert r.init_prior_dist_m == pytest.approx(np.linalg.norm(view_xy - prior[:2]), abs=1e-6)
            for stage in ("describe", "retrieve", "prior_filter", "extract", "lfr", "render", "match", "lift", "pnp"):
                assert stage in r.times
            assert r.t_init_s >= r.times["lfr"] and r.t_refine_s >= r.times["pnp"]
            assert r.funnel["n_candidates"] == LocalizerConfig().snnr_keep
            assert isinstance(r.funnel["gt_in_topk_25m"], bool) and "gt_chosen_10m" in r.funnel
    # the folder round trips and `meshloc evaluate` scores it the same way
    back = {r.name: r for r in read_results(out)}
    for n, r in by.items():
        assert back[n].status == r.status and back[n].reason == r.reason and back[n].n_inliers == r.n_inliers
        if r.pose is not None:
            assert back[n].pose.error(r.pose)[0] < 1e-6
    from meshloc.cli import app

    res = runner.invoke(app, ["evaluate", "--dataset", str(ds), "--results", str(out), "--thresholds", "0.5,2"])
    assert res.exit_code == 0, res.output
    import json

    metrics = json.loads((out / "metrics.json").read_text())
    n_within = sum(within(by[n].pose, data[n][1], 0.5, 2.0) for n in data)
    assert metrics["recall"][0] == pytest.approx(n_within / len(data), abs=1e-4)
    run = json.loads((out / "run.json").read_text())
    assert run["n_ok"] == sum(r.status == "ok" for r in results) and run["config"]["strategy"] == "gfr-snnr-lfr"


@pytest.mark.parametrize("matcher", ["sift", "xfeat"])
@pytest.mark.parametrize("strategy", STRATEGIES)
def test_every_strategy_runs(world, map_folder, strategy, matcher):
    _, _, data = world
    names = near_names(data)[:2] + ["far_top.png"]
    cfg = LocalizerConfig(strategy=strategy, matcher=matcher, **BASE)
    n_good = 0
    with Localizer.from_map(map_folder, cfg) as loc:
        for n in names:
            img, gt, prior = data[n]
            r = loc.localize(img, Camera.from_colmap(CAMERA), prior=prior, name=n, gt_pose=gt)
            assert r.status in ("ok", "no_fix") and (r.status == "ok") == (r.reason is None)
            if r.status == "ok":  # never a wrong fix
                assert within(r.pose, gt, 0.5, 2.0), (n, r.pose.error(gt))
                n_good += 1
            if n.startswith("far") and strategy != "oracle":
                assert r.status == "no_fix"
            if strategy == "oracle":  # refinement from the ground truth: the pose is found
                assert r.init_pose is gt and r.init_view_id is None
                if n.startswith("near"):
                    assert within(r.pose, gt, 0.25, 1.0), r.reason
            stages = set(r.times)
            assert ("describe" in stages) == (strategy in ("gfr", "gfr-lfr", "gfr-snnr-lfr"))
            assert ("prior_filter" in stages) == (strategy in ("snn-lfr", "gfr-snnr-lfr"))
            if r.init_view_id is not None or strategy == "oracle":
                assert ("lfr" in stages) == (strategy.endswith("lfr"))
            if r.status == "ok":
                assert r.n_inliers >= cfg.refine.min_inliers
                assert r.pose.error(r.init_pose)[0] > 1e-4 or r.pose.error(r.init_pose)[1] > 1e-3
    # gfr trusts the single retrieved view, which is a wrong one for the second query; every
    # re-ranking strategy (and refinement from the truth) localizes both
    assert n_good >= (1 if strategy == "gfr" else 2)


def test_bad_inputs_are_clear_errors_and_the_dataset_run_goes_on(world, map_folder, tmp_path):
    from meshloc.datasets import Prior, Query

    ds, _, data = world
    frame = GeoFrame(CRS, np.array(ORIGIN))
    cam = Camera.from_colmap(CAMERA)
    good = near_names(data)[0]
    img, gt, prior = data[good]
    imgs = tmp_path / "img"
    save_rgb(imgs / "good.png", img)
    save_rgb(imgs / "noprior.png", img)
    save_rgb(imgs / "outside.png", img)
    save_rgb(imgs / "small.png", cv2.resize(img, (300, 200)))
    save_rgb(imgs / "gone.png", img)
    queries = [Query(n, cam, imgs / n) for n in ("good.png", "gone.png", "small.png", "noprior.png", "outside.png")]
    priors = {n: Prior.from_local(n, prior, frame) for n in ("good.png", "gone.png", "small.png")}
    priors["outside.png"] = Prior.from_local("outside.png", [5000.0, 5000.0, 1.6], frame)
    bad = write_world_dataset(tmp_path / "bad", queries, {n: gt for n in ("good.png", "outside.png")}, priors)
    (bad / "queries" / "gone.png").unlink()

    cfg = LocalizerConfig(strategy="gfr-snnr-lfr", matcher="sift", **BASE)
    with Localizer.from_map(map_folder, cfg) as loc:
        results = {r.name: r for r in localize_dataset(loc, bad, tmp_path / "res", progress=False)}
        assert results["good.png"].status == "ok" and within(results["good.png"].pose, gt, 0.5, 2.0)
        assert results["gone.png"].reason.startswith("bad input") and "not found" in results["gone.png"].reason
        assert results["small.png"].reason.startswith("bad input") and "300x200" in results["small.png"].reason
        assert results["noprior.png"].reason.startswith("no prior")
        assert results["outside.png"].reason.startswith("no candidates")
        assert all(r.pose is None for n, r in results.items() if n != "good.png")
        # the single-query API raises instead
        with pytest.raises(InputError, match="not found"):
            loc.localize(bad / "queries" / "gone.png", cam, prior=prior)
        with pytest.raises(InputError, match="300x200"):
            loc.localize(bad / "queries" / "small.png", cam, prior=prior)
        with pytest.raises(LocalizationError, match="needs a prior"):
            loc.localize(img, cam, prior=None)
        r = loc.localize(img, cam, prior=[5000.0, 5000.0], name="far")
        assert r.status == "no_fix" and r.reason.startswith("no candidates")
        with pytest.raises(MeshlocError, match="unknown"):
            localize_dataset(loc, bad, tmp_path / "res2", progress=False, names=["unknown.png"])
    with Localizer.from_map(map_folder, LocalizerConfig(strategy="oracle", matcher="sift", **BASE)) as loc:
        with pytest.raises(LocalizationError, match="ground-truth"):
            loc.localize(img, cam, name="x")


def test_a_map_with_another_descriptor_is_refused(map_folder):
    with pytest.raises(InputError, match=f"built with descriptor '{DESCRIPTOR}'.*'gem-xfeat'"):
        Localizer.from_map(map_folder, LocalizerConfig(descriptor="gem-xfeat", matcher="sift"))
    Localizer.from_map(map_folder, LocalizerConfig(descriptor=DESCRIPTOR, matcher="sift")).close()


def test_a_dataset_in_another_frame_is_refused(world, map_folder, tmp_path):
    from meshloc.datasets import DatasetInfo, write_dataset

    ds = tmp_path / "other"
    shutil.copytree(world[0] / "mesh", ds / "mesh")
    write_dataset(ds, DatasetInfo(name="o", kind="outdoor", crs=None, origin=(0, 0, 0), mesh=("mesh/scene.glb",)), [])
    with Localizer.from_map(map_folder, LocalizerConfig(matcher="sift")) as loc:
        with pytest.raises(InputError, match="frame"):
            localize_dataset(loc, ds, tmp_path / "r", progress=False)


def test_cli_localize_writes_results_and_match_images(world, tmp_path):
    from meshloc.cli import app

    ds, map_dir, data = world
    names = near_names(data)[:2] + ["far_sky.png"]
    out = tmp_path / "res"
    res = runner.invoke(app, ["localize", "--map", str(map_dir), "--dataset", str(ds), "--out", str(out),
                              "--strategy", "snn-lfr", "--matcher", "sift", "--viz", "--quiet", "--threads", "1",
                              "--queries", ",".join(names), "--iterations", "2", "--min-inliers", "20"])
    assert res.exit_code == 0, res.output
    assert "queries localized" in res.output
    back = {r.name: r for r in read_results(out)}
    assert set(back) == set(names) and back["far_sky.png"].status == "no_fix"
    for n in names[:2]:  # both near queries are localized, and well
        assert back[n].status == "ok" and within(back[n].pose, data[n][1], 0.5, 2.0), (n, back[n].reason)
    for n in names:
        png = cv2.imread(str(out / "viz" / viz_file_name(n)))
        refined = back[n].status == "ok" or back[n].n_matches > 0
        assert png is not None and png.shape[0] == 240 + 28
        if refined:  # query | render side by side
            assert png.shape[1] == 2 * 320
    bad = runner.invoke(app, ["localize", "--map", str(map_dir), "--dataset", str(ds), "--out", str(out),
                              "--descriptor", "gem-xfeat"])
    assert bad.exit_code == 2 and "descriptor" in bad.output


def test_query_package_checks_its_inputs():
    cam = Camera.from_colmap(CAMERA)
    img = np.zeros((240, 320, 3), np.uint8)
    QueryPackage("q", img, cam, gravity=[0, 0, 2])
    with pytest.raises(InputError, match="RGB uint8"):
        QueryPackage("q", img.astype(np.float32), cam)
    with pytest.raises(InputError, match="gravity"):
        QueryPackage("q", img, cam, gravity=[0, 0, 0])
    with pytest.raises(InputError, match="EQUIRECTANGULAR"):
        QueryPackage("q", np.zeros((100, 200, 3), np.uint8), Camera.equirectangular(200))
    assert viz_file_name("a/b.c.jpg") == "a__b.c.png"


def test_match_image_draws_inliers_between_corresponding_pixels():
    from meshloc.evaluation.viz import GREEN, RED, TITLE_H, match_image

    q = np.zeros((80, 100, 3), np.uint8)
    r = np.zeros((40, 50, 3), np.uint8)  # half size: drawn at twice its size beside the query
    kq = np.array([[10.5, 20.5], [60.5, 70.5]])
    kr = np.array([[30.25, 10.25], [5.25, 5.25]])  # render pixel (30, 10) -> canvas (100 + 60, 20)
    img = match_image(q, r, kq, kr, np.array([True, False]), title="t")
    assert img.shape == (80 + TITLE_H, 200, 3)
    def near(px, colour):  # anti-aliased drawing: close to the colour
        return np.abs(px.astype(int) - colour).max() < 40

    row = 20 + TITLE_H
    assert near(img[row, 100], GREEN)  # the inlier line passes the seam at its height
    assert near(img[row, 160], GREEN) and near(img[row, 10], GREEN)
    assert near(img[70 + TITLE_H, 60], RED)  # the outlier is a dot, no line
    assert img[TITLE_H + 40:TITLE_H + 60, 70:150].max() == 0
    alone = match_image(q, None, title="no render")
    assert alone.shape == (80 + TITLE_H, 100, 3)


# ------------------------------------------------------------------------------ verification
def test_verification_keeps_right_fixes_with_a_confidence_and_std(world, map_folder):
    """The city preset's verification on easy queries: right fixes stay ok and carry their quality."""
    _, _, data = world
    cfg = config_from_preset("city", strategy="gfr-snnr-lfr", matcher="xfeat", **BASE)
    n_ok = 0
    with Localizer.from_map(map_folder, cfg) as loc:
        for n in near_names(data)[:3]:
            img, gt, prior = data[n]
            r = loc.localize(img, Camera.from_colmap(CAMERA), prior=prior, name=n)
            if r.status != "ok":
                assert r.reason.startswith(("too few", "reprojection", "verification failed")), r.reason
                continue
            n_ok += 1
            assert within(r.pose, gt, 0.5, 2.0)
            assert 0.0 <= r.confidence <= 1.0
            stds = (r.std_x_m, r.std_y_m, r.std_z_m)
            assert all(v is not None and 0 < v < 0.5 for v in stds) and 0 < r.std_rot_deg < 2.0, (stds, r.std_rot_deg)
            # XFeat has no cheaper match: its own is counted, under the full threshold
            assert r.funnel["verify_coverage"] > 0 and "verify_rr_agree" in r.funnel
            assert "verify_rr_cheap_agree" not in r.funnel
            assert "verify" in r.times
    assert n_ok >= 2


def test_verification_rejects_a_fix_far_from_its_prior_and_works_without_one(world, map_folder):
    """gfr does not use the prior to initialize, so a prior 80 m away is only seen by verification."""
    _, _, data = world
    verify = {"prior_sigmas": 3.0, "prior_min_m": 10.0}
    cfg = config_from_preset("city", strategy="gfr", matcher="xfeat", verify=verify, **BASE)
    name = next(n for n in near_names(data))
    img, gt, prior = data[name]
    cam = Camera.from_colmap(CAMERA)
    with Localizer.from_map(map_folder, cfg) as loc:
        right = loc.localize(img, cam, prior=prior, name=name)
        moved = loc.localize(img, cam, prior=prior + np.array([80.0, 0.0, 0.0]), name=name)
        none = loc.localize(img, cam, prior=None, name=name)
    assert right.status == "ok" and within(right.pose, gt, 0.5, 2.0), right.reason
    assert moved.status == "no_fix" and moved.pose is None
    assert moved.reason.startswith("verification failed: prior: ") and "\n" not in moved.reason
    assert moved.funnel["verify_prior_dist_m"] > 70
    # the same query without a prior: the prior check has nothing to compare, the others pass
    assert none.status == "ok" and within(none.pose, gt, 0.5, 2.0) and none.confidence is not None
    assert "verify_prior_dist_m" not in none.funnel


def _refined_and_aside(img, cam, gt, renderer, matcher):
    """A right refinement from the true pose, and a pose 3 m aside and 10° off that keeps its inliers."""
    ref = refine_pose(img, cam, gt, renderer, matcher, RefineConfig())
    assert ref.pose is not None
    side = Pose.from_center(Pose.from_yaw_pitch([0, 0, 0], gt.yaw_pitch_roll[0] + 10, 0).R,
                            ref.pose.center + [3.0, 0.0, 0.0])
    return ref, side


def test_verification_rejects_a_wrong_pose_that_the_inliers_accepted(world, map_folder):
    """A right refinement whose pose is replaced by one 3 m aside: its inliers are as many as before,
    but a render at that pose no longer agrees with the query."""
    import dataclasses

    from meshloc import features
    from meshloc.localization.verify import VerifyConfig, gather_evidence, verdict

    _, _, data = world
    name = near_names(data)[0]
    img, gt, _ = data[name]
    cam = Camera.from_colmap(CAMERA)
    m = features.create("xfeat", max_size=1000, max_keypoints=1024)
    import renderers

    cfg = config_from_preset("city").verify  # the thresholds that ship
    # verification is on by default; its re-render counts the cheap match, and XFeat's only match under
    # the full threshold
    assert cfg.rerender_match == "cheap" and cfg.rerender_min_ratio is not None and cfg != VerifyConfig()
    with renderers.create("embree", map_folder.load_scene()) as r, torch_threads(1):
        ref, side = _refined_and_aside(img, cam, gt, r, m)
        kw = dict(scale=1.0, prior_xy=None, prior_acc_m=None, renderer=r, matcher=m, max_rel_jump=0.05)
        good = gather_evidence(ref, cam, cfg, **kw)
        bad = gather_evidence(dataclasses.replace(ref, pose=side), cam, cfg, **kw)
    assert good.n_inliers == bad.n_inliers  # what the inlier gate saw is the same
    assert good.rr_cheap_agree is None and bad.rr_cheap_agree is None  # no cheaper match than its own
    assert verdict(good, cfg) is None and good.rr_ratio > 0.8, good.rr_ratio
    why = verdict(bad, cfg)
    assert why is not None and why.startswith("verification failed: re-render: "), (why, bad.rr_ratio)
    assert bad.rr_ratio < cfg.rerender_min_ratio <= good.rr_ratio


def test_cheap_rerender_match_separates_the_right_pose_from_a_wrong_one(world, map_folder):
    """XFeat-LighterGlue's cheap re-render match (mutual NN on the render's XFeat features) tells the
    right pose from one 3 m aside, like the full match, from the same render ("both")."""
    import dataclasses

    from meshloc import features
    from meshloc.localization.verify import VerifyConfig, gather_evidence

    _, _, data = world
    img, gt, _ = data[near_names(data)[0]]
    cam = Camera.from_colmap(CAMERA)
    m = features.create("xfeat-lighterglue", max_size=1000, max_keypoints=1024)
    import renderers

    both, cheap = VerifyConfig(rerender_match="both"), VerifyConfig(rerender_match="cheap")
    with renderers.create("embree", map_folder.load_scene()) as r, torch_threads(1):
        ref, side = _refined_and_aside(img, cam, gt, r, m)
        kw = dict(scale=1.0, prior_xy=None, prior_acc_m=None, renderer=r, matcher=m, max_rel_jump=0.05)
        good, bad = gather_evidence(ref, cam, both, **kw), gather_evidence(dataclasses.replace(ref, pose=side), cam,
                                                                           both, **kw)
        alone = gather_evidence(ref, cam, cheap, **kw)
    assert good.rr_cheap_matches > 0 and good.rr_cheap_matches != good.rr_matches  # two different matches
    assert good.rr_cheap_ratio > 3 * bad.rr_cheap_ratio and good.rr_ratio > 3 * bad.rr_ratio
    # the cheap mode computes the same cheap count, and no full one
    assert (alone.rr_cheap_agree, alone.rr_cheap_matches) == (good.rr_cheap_agree, good.rr_cheap_matches)
    assert alone.rr_agree is None and alone.rr_ratio is None


def test_min_confidence_turns_low_confidence_fixes_into_no_fix(world, tmp_path):
    from meshloc.cli import app

    ds, map_dir, data = world
    names = ",".join(near_names(data)[:2])
    args = ["localize", "--map", str(map_dir), "--dataset", str(ds), "--strategy", "gfr-snnr-lfr",
            "--matcher", "xfeat", "--quiet", "--threads", "1", "--queries", names]
    free = runner.invoke(app, args + ["--out", str(tmp_path / "free")])
    gated = runner.invoke(app, args + ["--out", str(tmp_path / "gated"), "--min-confidence", "1"])
    assert free.exit_code == 0 and gated.exit_code == 0, (free.output, gated.output)
    ok = [r for r in read_results(tmp_path / "free") if r.status == "ok"]
    assert ok and all(0 <= r.confidence <= 1 for r in ok)
    by = {r.name: r for r in read_results(tmp_path / "gated")}
    for r in ok:  # nothing is certain: every fix falls below 1
        g = by[r.name]
        assert g.status == "no_fix" and g.reason == f"low confidence: {r.confidence:.2f} < 1", g.reason
    # the columns are written and read back
    header = (tmp_path / "free" / "results.csv").read_text().splitlines()[0].split(",")
    assert {"confidence", "std_x_m", "std_y_m", "std_z_m", "std_rot_deg"} <= set(header)
    with pytest.raises(MeshlocError, match="min_confidence"):
        LocalizerConfig(min_confidence=1.5)


# ------------------------------------------------------------------------------ nothing lost
def _comparable(out: Path) -> tuple[str, list[dict]]:
    """poses.txt, and results.csv rows without the timing columns (they differ run to run)."""
    import csv

    with open(out / "results.csv", newline="") as f:
        rows = [{k: v for k, v in row.items() if not (k.startswith("t_") and k.endswith("_s"))}
                for row in csv.DictReader(f)]
    return (out / "poses.txt").read_text(), rows


SIGTERM_ARGS = ["--strategy", "snn-lfr", "--matcher", "sift", "--quiet", "--threads", "1"]


@pytest.fixture(scope="module")
def uninterrupted(world, tmp_path_factory):
    """The reference: the whole dataset localized in one go, as `meshloc localize` does."""
    from meshloc.cli import app

    ds, map_dir, _ = world
    out = tmp_path_factory.mktemp("whole") / "res"
    res = runner.invoke(app, ["localize", "--map", str(map_dir), "--dataset", str(ds), "--out", str(out),
                              *SIGTERM_ARGS])
    assert res.exit_code == 0, res.output
    assert not (out / ".journal.jsonl").exists()  # a finished run leaves no journal behind
    return out


def test_sigterm_mid_run_keeps_the_finished_rows_and_resume_gives_the_same_files(world, uninterrupted, tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys
    import time

    ds, map_dir, data = world
    out = tmp_path / "res"
    cmd = [sys.executable, "-c", "from meshloc.cli import app; app()", "localize", "--map", str(map_dir),
           "--dataset", str(ds), "--out", str(out), *SIGTERM_ARGS]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYOPENGL_PLATFORM": "egl"})
    journal = out / ".journal.jsonl"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        if journal.is_file() and len(journal.read_text().splitlines()) >= 3:  # key + two finished queries
            break
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[0]
    proc.send_signal(signal.SIGTERM)
    output = proc.communicate(timeout=120)[0]
    assert proc.returncode == 130, output
    assert "interrupted:" in output and "--resume" in output
    run = json.loads((out / "run.json").read_text())
    kept = read_results(out)
    assert run["complete"] is False and run["n_planned"] == len(data)
    assert 2 <= len(kept) == run["n_queries"] < len(data)
    assert journal.is_file()
    # the kept rows are the reference's rows
    ref_poses, ref_rows = _comparable(uninterrupted)
    _, rows = _comparable(out)
    assert all(row in ref_rows for row in rows)

    from meshloc.cli import app

    res = runner.invoke(app, ["localize", "--map", str(map_dir), "--dataset", str(ds), "--out", str(out),
                              *SIGTERM_ARGS, "--resume"])
    assert res.exit_code == 0, res.output
    assert _comparable(out) == (ref_poses, ref_rows)
    assert json.loads((out / "run.json").read_text())["complete"] is True and not journal.exists()


def test_an_interrupted_run_resumes_only_with_the_same_settings(world, uninterrupted, tmp_path, monkeypatch):
    from meshloc.errors import Interrupted
    from meshloc.localization import localizer as localizer_mod
    from meshloc.localization.run import localize_queries

    ds, map_dir, data = world
    cfg = config_from_preset("city", strategy="snn-lfr", matcher="sift", threads=1)
    real_run = localizer_mod.Localizer.run
    calls = []

    def stop_at_the_fourth(self, pkg, times=None):
        calls.append(pkg.name)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real_run(self, pkg, times)

    monkeypatch.setattr(localizer_mod.Localizer, "run", stop_at_the_fourth)
    out = tmp_path / "res"
    with pytest.raises(Interrupted, match="3 of 11 queries finished"):
        localize_queries(map_dir, cfg, ds, out, progress=False)
    assert len(read_results(out)) == 3
    with pytest.raises(InputError, match="other settings"):  # another matcher cannot continue this run
        localize_queries(map_dir, config_from_preset("city", strategy="snn-lfr", matcher="xfeat", threads=1),
                         ds, out, progress=False, resume=True)
    monkeypatch.setattr(localizer_mod.Localizer, "run", real_run)
    calls.clear()
    results = localize_queries(map_dir, cfg, ds, out, progress=False, resume=True)
    assert len(results) == len(data) and len(calls) == 0  # the patched run is gone: nothing counted twice
    assert [r.name for r in results] == [r.name for r in read_results(uninterrupted)]
    assert _comparable(out) == _comparable(uninterrupted)


def test_an_internal_error_costs_one_query_and_its_traceback_goes_to_errors_log(world, uninterrupted, tmp_path,
                                                                                 monkeypatch):
    from meshloc.localization import localizer as localizer_mod
    from meshloc.localization.run import localize_queries

    ds, map_dir, data = world
    names = near_names(data)[:3]
    real_run = localizer_mod.Localizer.run

    def broken_on_the_second(self, pkg, times=None):
        if pkg.name == names[1]:
            raise ZeroDivisionError("a bug\nover two lines")
        return real_run(self, pkg, times)

    monkeypatch.setattr(localizer_mod.Localizer, "run", broken_on_the_second)
    out = tmp_path / "res"
    cfg = config_from_preset("city", strategy="snn-lfr", matcher="sift", threads=1)
    by = {r.name: r for r in localize_queries(map_dir, cfg, ds, out, progress=False, names=names)}
    assert by[names[1]].status == "no_fix"
    assert by[names[1]].reason == "internal error: ZeroDivisionError: a bug over two lines"
    ref = {r.name: r for r in read_results(uninterrupted)}
    for n in (names[0], names[2]):  # the others are as in a run without the bug
        assert (by[n].status, by[n].reason, by[n].n_inliers) == (ref[n].status, ref[n].reason, ref[n].n_inliers)
    log = (out / "errors.log").read_text()
    assert f"--- query {names[1]}" in log and "Traceback" in log and "ZeroDivisionError" in log
    assert names[0] not in log
    assert read_results(out)[1].reason == by[names[1]].reason


def test_cheap_lfr_confirms_the_best_of_its_ranking_with_the_full_matcher():
    """Cheap counts rank, the ``confirm`` best are counted again by the full matcher, and the
    best full count wins even where an unconfirmed cheap count is higher."""
    from types import SimpleNamespace

    from meshloc.features import Matches
    from meshloc.localization.strategies import lfr_scores

    def matches(n: int) -> Matches:
        k = np.zeros((n, 2))
        return Matches(k, k, np.ones(n, np.float32), np.arange(n), np.arange(n))

    cheap = {0: 30, 1: 50, 2: 45, 3: 10}
    full = {0: 400, 1: 20, 2: 200, 3: 500}
    feats = {i: SimpleNamespace(view=i, extra={}) for i in cheap}
    calls = []
    m = SimpleNamespace(match_cheap=lambda q, f: matches(cheap[f.view]), has_cheap_match=True,
                        match_features=lambda q, f: (calls.append(f.view), matches(full[f.view]))[1])
    q = SimpleNamespace(extra={})
    s = lfr_scores(q, [0, 1, 2, 3], feats.__getitem__, m, verify=False, cheap=True, confirm=2)
    assert sorted(calls) == [1, 2]  # the cheap ranking's two best
    assert [x.full for x in s] == [False, True, True, False]
    assert best_lfr(s).view_id == 2 and best_lfr(s).matches is not None and len(best_lfr(s).matches) == 200
    calls.clear()
    s = lfr_scores(q, [0, 1, 2, 3], feats.__getitem__, m, verify=False)  # full on every candidate
    assert calls == [0, 1, 2, 3] and best_lfr(s).view_id == 3
    calls.clear()
    m.has_cheap_match = False  # a matcher whose cheap match is its full one: each candidate matched once
    s = lfr_scores(q, [0, 1, 2, 3], feats.__getitem__, m, verify=False, cheap=True, confirm=3)
    assert calls == [0, 1, 2, 3] and all(x.full for x in s)
