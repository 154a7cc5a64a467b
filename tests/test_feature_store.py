"""The map's feature store: quantization, the build's shared XFeat pass, lifting, fingerprints,
localization from the store against the render path, and adding a family later."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from meshloc.errors import InputError, MeshlocError
from meshloc.geometry.camera import Camera
from meshloc.geometry.geo import GeoFrame
from meshloc.geometry.lifting import lift_keypoints
from meshloc.geometry.pose import Pose
from meshloc.mapping.feature_store import (
    KEYPOINT_STEPS, ChunkFeatures, FeatureStore, dequantize_descriptors, dequantize_keypoints, quantize_descriptors,
    quantize_keypoints, write_store,
)

CRS = "EPSG:32633"
ORIGIN = (391000.0, 5820000.0, 34.0)
MAP_CAMERA = "PINHOLE 320 256 277.13 277.13 160 128"  # sides multiples of 32: the shared XFeat pass
QUERY_CAMERA = "PINHOLE 320 240 277.13 277.13 160 120"
DESCRIPTOR_OPTIONS = {"input_size": [320, 256], "n_clusters": 16, "pca_dim": 64}


# ---------------------------------------------------------------------------- quantization
def test_quantization_round_trips_within_its_steps():
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 4000, (500, 2))
    assert np.abs(dequantize_keypoints(quantize_keypoints(kp)) - kp).max() <= 0.5 / KEYPOINT_STEPS + 1e-9
    d = rng.normal(size=(500, 64)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    codes, scales = quantize_descriptors(d)
    back = dequantize_descriptors(codes, scales)
    assert codes.dtype == np.int8 and scales.dtype == np.float16
    # the step of a row is its largest component / 127
    assert np.all(np.abs(back - d).max(axis=1) <= np.abs(d).max(axis=1) / 127 * 0.5 * 1.01 + 1e-4)
    assert ((back * d).sum(1) / np.linalg.norm(back, axis=1)).min() > 0.999  # cosine
    binary = rng.integers(0, 256, (10, 32), dtype=np.uint8)
    c, s = quantize_descriptors(binary)
    assert s is None and np.array_equal(dequantize_descriptors(c, s), binary)


def test_store_writes_and_reads_views(tmp_path):
    rng = np.random.default_rng(1)
    views = []
    for n in (5, 0, 7):
        k = rng.uniform(0, 320, (n, 2))
        d = rng.normal(size=(n, 64)).astype(np.float32)
        z = rng.uniform(1, 90, n)
        z[:1] = np.nan
        views.append((k, d, z))
    chunks = [ChunkFeatures.of(views[:2]), ChunkFeatures.of(views[2:])]
    e = write_store(tmp_path / "s", chunks, {"family": "xfeat", "max_keypoints": 1024})
    st = FeatureStore(tmp_path / "s", expected=e)
    assert st.n_views == 3 and e["n_keypoints"] == 12
    for i, (k, d, z) in enumerate(views):
        v = st.view(i)
        assert len(v.keypoints) == len(k)
        assert np.abs(v.keypoints - k).max(initial=0) <= 0.5 / KEYPOINT_STEPS + 1e-9
        assert np.array_equal(np.isnan(v.depth), np.isnan(z))
        ok = np.isfinite(z)
        assert np.all(np.abs(v.depth[ok] - z[ok]) <= z[ok] * 2.0 ** -11 + 1e-6)  # float16: 11 bits


@pytest.mark.parametrize("bits", [8, 7, 6, 4])
def test_packed_descriptors_read_back_within_their_steps(tmp_path, bits):
    """A store packs float descriptors into ``bits`` per component (the int8 codes of the chunks
    requantized to -q..q): each reads back within half a step of both roundings, the file holds
    ceil(64 bits / 8) bytes per keypoint, and store.json says how it was written."""
    from meshloc.mapping.feature_store import pack_codes, unpack_codes

    rng = np.random.default_rng(bits)
    codes = rng.integers(-127, 128, (50, 64)).astype(np.int8)
    q = (1 << (bits - 1)) - 1
    back = unpack_codes(pack_codes(codes, bits), bits, 64)
    assert back.min() >= -q and back.max() <= q
    assert np.array_equal(back, np.rint(codes * (q / 127.0)).astype(np.int16))
    d = rng.normal(size=(40, 64)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    views = [(rng.uniform(0, 320, (n, 2)), d[a:a + n], rng.uniform(1, 50, n)) for a, n in ((0, 25), (25, 0), (25, 15))]
    sky = ChunkFeatures.of([(np.zeros((0, 2)), np.zeros((0, 64), np.float32), np.zeros(0))])  # no keypoints at all
    e = write_store(tmp_path / "s", [ChunkFeatures.of(views), sky], {"family": "xfeat", "max_keypoints": 1024}, bits=bits)
    st = FeatureStore(tmp_path / "s", expected=e)
    assert e["descriptor_bits"] == bits and e["dim"] == 64
    assert st.descriptors.shape == (40, 64 if bits == 8 else -(-64 * bits // 8))
    assert st.n_views == 4 and len(st.view(3).descriptors) == 0
    got = np.concatenate([st.view(i).descriptors for i in range(3)])
    step = np.abs(d).max(axis=1, keepdims=True)
    assert np.all(np.abs(got - d) <= step * (0.5 / 127 + 0.5 / q) * 1.01 + 1e-4)
    cos = (got * d).sum(1) / np.linalg.norm(got, axis=1)
    assert cos.min() > {8: 0.999, 7: 0.998, 6: 0.99, 4: 0.9}[bits]


def test_the_default_store_is_at_most_64_kb_per_view_at_1024_keypoints(tmp_path):
    from meshloc.mapping import MapConfig
    from meshloc.mapping.feature_store import DESCRIPTOR_BITS

    rng = np.random.default_rng(3)
    views = [(rng.uniform(0, 640, (1024, 2)), rng.normal(size=(1024, 64)).astype(np.float32), rng.uniform(1, 50, 1024))]
    default = write_store(tmp_path / "s", [ChunkFeatures.of(views)], {"family": "xfeat", "max_keypoints": 1024})
    eight = write_store(tmp_path / "s8", [ChunkFeatures.of(views)], {"family": "xfeat", "max_keypoints": 1024}, bits=8)
    assert default["descriptor_bits"] == DESCRIPTOR_BITS == MapConfig().local_descriptor_bits == 6
    assert eight["descriptor_bits"] == 8
    assert default["bytes_per_view"] <= 64 * 1024 < eight["bytes_per_view"]  # the target at 1024 keypoints


# ---------------------------------------------------------------------------- a map with a store
@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """(dataset, map folder with the xfeat store and kept renders, queries {name: (image, gt, prior)})."""
    import cv2

    import renderers
    from meshloc.datasets import DatasetInfo, Prior, Query, write_dataset
    from meshloc.geometry.scene import MeshScene
    from meshloc.mapping import MapConfig, MapFolder, build_map
    from meshloc.meshes.io import save_scene
    from meshloc.synth.primitives import example_scene

    root = tmp_path_factory.mktemp("fs")
    ds = root / "ds"
    (ds / "mesh").mkdir(parents=True)
    save_scene(MeshScene(example_scene().parts, origin=np.array(ORIGIN), crs=CRS), ds / "mesh" / "scene.glb")
    info = DatasetInfo(name="fs", kind="outdoor", crs=CRS, origin=ORIGIN, mesh=("mesh/scene.glb",))
    write_dataset(ds, info, [], {}, {})
    cfg = MapConfig(sampler="grid", grid_spacing=8.0, yaws=8, camera=MAP_CAMERA, descriptor="vlad-xfeat",
                    descriptor_options=DESCRIPTOR_OPTIONS, keep_renders=True, fit_views=48)
    build_map(ds, root / "map", cfg, progress=False)
    m = MapFolder.load(root / "map")
    cam = Camera.from_colmap(QUERY_CAMERA)
    frame = GeoFrame(CRS, np.array(ORIGIN))
    rng = np.random.default_rng(5)
    data = {}
    with renderers.create("embree", m.load_scene()) as r:
        for i in rng.permutation(m.n_views):
            if len(data) == 8:
                break
            vp = m.view_pose(int(i))
            ren = r.render(cam, vp)
            if ren.mask.mean() < 0.8 or not 4.0 < np.median(ren.depth[ren.mask]) < 20.0:
                continue
            y, p, _ = vp.yaw_pitch_roll
            c = vp.center + np.r_[rng.uniform(-0.8, 0.8, 2), 0.0]
            pose = Pose.from_yaw_pitch(c, y + rng.uniform(-8, 8), p + rng.uniform(-3, 3))
            img = r.render(cam, pose).rgb
            img = np.clip(255 * (img / 255.0) ** 0.85 * 0.95 + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
            data[f"q{len(data)}.png"] = (img, pose, c + np.r_[rng.normal(0, 2.0, 2), 0.0])
    queries, gt, priors = [], {}, {}
    for name, (img, pose, prior) in data.items():
        (root / "img").mkdir(exist_ok=True)
        cv2.imwrite(str(root / "img" / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        queries.append(Query(name, cam, root / "img" / name))
        gt[name], priors[name] = pose, Prior.from_local(name, prior, frame, h_acc_m=2.0)
    write_dataset(ds, info, queries, gt, priors)
    return ds, root / "map", data


def test_store_holds_every_view_lifted_as_the_refinement_would(world):
    import renderers
    from meshloc import features
    from meshloc.mapping import MapFolder

    _, map_dir, _ = world
    m = MapFolder.load(map_dir)
    st = m.feature_store("xfeat")
    e = m.manifest["local_features"]["xfeat"]
    assert st.n_views == m.n_views and e["n_keypoints"] == int(st.offsets[-1]) > 50 * m.n_views
    # uint16 xy, 64 codes of b bits (6 by default: 48 bytes), float16 scale and depth (56 bytes a keypoint),
    # + 2 for an int16 label
    assert st.bits == 6
    per_kp = 4 + 64 * st.bits // 8 + 4 + (2 if st.labels is not None else 0)
    assert e["bytes_per_view"] <= per_kp * e["keypoints_per_view"] + 64
    xf = features.create("xfeat", max_keypoints=1024)
    with renderers.create("embree", m.load_scene()) as r:
        for i in (3, 17, 40):
            v = st.view(i)
            pose = m.view_pose(i)
            ren = r.render(m.camera, pose)
            f = xf.extract(ren.rgb)  # a separate extraction gives the stored keypoints (shared pass)
            assert len(f) == len(v.keypoints)
            assert np.abs(f.keypoints - v.keypoints).max(initial=0) <= 0.5 / KEYPOINT_STEPS + 1e-6
            cos = (dequantized := v.descriptors) @ f.descriptors.numpy().T
            assert np.diag(cos).min(initial=1) > 0.985 and dequantized.dtype == np.float32  # 6-bit codes
            lifted = lift_keypoints(f.keypoints, ren.depth, m.camera, pose, max_rel_jump=0.05)
            assert np.array_equal(lifted.valid, v.valid)
            pts = v.points_world(m.camera, pose)
            err = np.linalg.norm(pts[v.valid] - lifted.points3d[v.valid], axis=1)
            # float16 depth: 1 part in 2048 of the distance, plus the 1/16 px keypoint step
            assert np.all(err <= lifted.depth[v.valid] * (2.0 ** -11 + 0.5 / KEYPOINT_STEPS / 277.13) + 1e-6)


def test_global_descriptors_are_the_same_with_the_shared_pass(world):
    from meshloc.mapping import MapFolder

    _, map_dir, _ = world
    m = MapFolder.load(map_dir)
    d = m.descriptor()
    ids = [0, 9, 33]
    again = d.describe([m.cached_render(i) for i in ids])
    # JPEG-kept renders differ slightly from the renders the build described
    assert (again * np.asarray(m.descriptors)[ids]).sum(1).min() > 0.95


def test_localizing_from_the_store_agrees_with_the_render_path(world, tmp_path):
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset
    from meshloc.localization.view_features import StoredViewFeatures

    ds, map_dir, data = world
    got = {}
    for stored in (True, False):
        cfg = config_from_preset("city", threads=1, max_keypoints=1024, stored_features=stored,
                                 refine={"min_inliers": 20})
        with Localizer.from_map(map_dir, cfg) as loc:
            assert isinstance(loc.view_features, StoredViewFeatures) == stored
            res = localize_dataset(loc, ds, tmp_path / str(stored), progress=False)
        got[stored] = {r.name: r for r in res}
        if stored:  # no render at all: LFr and the refinement's round ran on stored features
            assert all(r.times.get("render", 0.0) == 0.0 for r in res)
    recall = {k: sum(r.status == "ok" and r.pose.error(data[n][1])[0] <= 0.5 and r.pose.error(data[n][1])[1] <= 2.0
                     for n, r in v.items()) for k, v in got.items()}
    assert recall[False] >= 5  # the scene is easy: most queries localize
    assert abs(recall[True] - recall[False]) <= 1, recall


def test_the_stored_first_round_needs_map_views_near_the_query_size(world, tmp_path):
    """Map views much smaller than the query's matching size: LFr still reads the store, the first
    round renders at the view's pose with the query's intrinsics (as without a store)."""
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset

    ds, map_dir, data = world
    renders = {}
    for scale in (0.5, 1.5):  # the map's 320 px views against 320 px queries: fit, then "too small"
        cfg = config_from_preset("city", threads=1, max_keypoints=1024, refine={"min_inliers": 20},
                                 stored_round_min_scale=scale)
        with Localizer.from_map(map_dir, cfg) as loc:
            assert loc.stored_round_fits(Camera.from_colmap(QUERY_CAMERA)) == (scale <= 1.0)
            res = localize_dataset(loc, ds, tmp_path / str(scale), progress=False)
        renders[scale] = [r.times.get("render", 0.0) for r in res if r.status == "ok"]
        assert len(renders[scale]) >= 5, scale
    assert all(t == 0.0 for t in renders[0.5]) and all(t > 0.0 for t in renders[1.5])
    with pytest.raises(MeshlocError, match="stored_round_min_scale"):
        config_from_preset("city", stored_round_min_scale=-1)


def test_an_ablation_row_reads_the_store_as_localize_does(world, tmp_path):
    """The grid measures the pipeline ``meshloc localize`` runs: a row whose matcher's family the map
    stores gives localize's answers (same view, inliers and pose), and renders no LFr candidate."""
    from meshloc.evaluation.ablation import AblationSpec, run_ablation
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset

    ds, map_dir, _ = world
    cfg = config_from_preset("city", threads=1, max_keypoints=1024, refine={"min_inliers": 20})
    with Localizer.from_map(map_dir, cfg) as loc:
        want = {r.name: r for r in localize_dataset(loc, ds, tmp_path / "localize", progress=False)}
    spec = AblationSpec(strategies=(cfg.strategy,), matchers=(cfg.matcher,), base=cfg, match_images=False)
    res = run_ablation(map_dir, ds, tmp_path / "grid", spec, progress=False, report=False, log=lambda s: None)
    got = {r.name: r for r in res.runs[0].results}
    assert set(got) == set(want) and sum(r.status == "ok" for r in want.values()) >= 5
    for n, w in want.items():
        g = got[n]
        assert (g.status, g.reason, g.init_view_id, g.n_inliers) == (w.status, w.reason, w.init_view_id, w.n_inliers), n
        assert (g.pose is None) == (w.pose is None)
        if w.pose is not None:
            assert np.allclose(g.pose.R, w.pose.R, atol=1e-9) and np.allclose(g.pose.t, w.pose.t, atol=1e-9)
        assert g.times.get("render", 0.0) == 0.0  # LFr's candidates and the first round: stored, not rendered


def test_the_six_bit_default_store_localizes_as_an_eight_bit_one(world, tmp_path):
    """The default xfeat store (6 bits, 56 bytes a keypoint) against the same map re-packed at 8 bits
    (``map add-features --descriptor-bits 8``, the format before 6 became the default): the same
    queries localize, each as far from the truth (to 10 cm)."""
    from typer.testing import CliRunner

    from meshloc.cli import app
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset
    from meshloc.mapping import MapFolder

    ds, map_dir, data = world
    m8 = tmp_path / "m8"
    shutil.copytree(map_dir, m8)
    res = CliRunner().invoke(app, ["map", "add-features", str(m8), "--family", "xfeat", "--descriptor-bits", "8",
                                   "--overwrite", "--no-progress"])
    assert res.exit_code == 0, res.output
    st8, st6 = MapFolder.load(m8).feature_store("xfeat"), MapFolder.load(map_dir).feature_store("xfeat")
    assert st6.bits == 6 and st6.descriptors.shape[1] == 48 and st8.bits == 8
    per_kp = {k: st.info["bytes"] / st.info["n_keypoints"] for k, st in (("8", st8), ("6", st6))}
    assert per_kp["6"] < 0.8 * per_kp["8"], per_kp
    got = {}
    for name, folder in (("8", m8), ("6", map_dir)):
        cfg = config_from_preset("city", threads=1, max_keypoints=1024, refine={"min_inliers": 20})
        with Localizer.from_map(folder, cfg) as loc:
            got[name] = {r.name: r for r in localize_dataset(loc, ds, tmp_path / name, progress=False)}
    ok8 = {n for n, r in got["8"].items() if r.status == "ok"}
    ok6 = {n for n, r in got["6"].items() if r.status == "ok"}
    assert len(ok8) >= 5 and len(ok8 ^ ok6) <= 1, (ok8, ok6)
    for n in ok8 & ok6:  # as far from the truth either way (a single fix moves by a few cm with its matches)
        e8, e6 = got["8"][n].pose.error(data[n][1])[0], got["6"][n].pose.error(data[n][1])[0]
        assert abs(e6 - e8) < 0.1, (n, e8, e6)


def test_a_map_without_a_store_still_localizes(world, tmp_path):
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset
    from meshloc.localization.view_features import ViewFeatures
    from meshloc.mapping import MapFolder

    ds, map_dir, data = world
    bare = tmp_path / "bare"
    shutil.copytree(map_dir, bare)
    shutil.rmtree(bare / "features")
    man = json.loads((bare / "manifest.json").read_text())
    man["local_features"] = {}
    man["files"] = {k: v for k, v in man["files"].items() if not k.startswith("features/")}
    (bare / "manifest.json").write_text(json.dumps(man))
    assert MapFolder.load(bare).feature_families == []
    cfg = config_from_preset("city", threads=1, max_keypoints=1024, refine={"min_inliers": 20})
    with Localizer.from_map(bare, cfg) as loc:
        assert isinstance(loc.view_features, ViewFeatures)
        res = localize_dataset(loc, ds, tmp_path / "r", progress=False)
    assert sum(r.status == "ok" for r in res) >= 5
    assert all(r.times.get("render", 0.0) > 0 for r in res if r.status == "ok")


def test_a_store_that_does_not_match_its_manifest_refuses_to_load(world, tmp_path):
    from meshloc.mapping import MapFolder

    _, map_dir, _ = world
    bad = tmp_path / "bad"
    shutil.copytree(map_dir, bad)
    with open(bad / "features" / "xfeat" / "depth.npy", "ab") as f:
        f.write(b"\0" * 16)  # a damaged file: its size is not the recorded one
    with pytest.raises(InputError, match="depth.npy.*damaged"):
        MapFolder.load(bad).feature_store("xfeat")
    shutil.copy(map_dir / "features" / "xfeat" / "depth.npy", bad / "features" / "xfeat" / "depth.npy")
    man = json.loads((bad / "manifest.json").read_text())
    man["local_features"]["xfeat"]["n_keypoints"] += 1  # the manifest speaks of another store
    (bad / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(InputError, match="n_keypoints.*does not match"):
        MapFolder.load(bad).feature_store("xfeat")


def test_add_features_stores_another_family_without_rerendering(world, tmp_path):
    import renderers
    from typer.testing import CliRunner

    from meshloc.cli import app
    from meshloc.mapping import MapFolder

    _, map_dir, _ = world
    m2 = tmp_path / "m2"
    shutil.copytree(map_dir, m2)
    calls = []
    real = renderers.create

    def spy(*a, **kw):
        calls.append(a[0])
        return real(*a, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(renderers, "create", spy)
        res = CliRunner().invoke(app, ["map", "add-features", str(m2), "--family", "orb", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert calls == []  # kept renders: RGB read, depth ray cast, nothing rendered
    m = MapFolder.load(m2)
    assert set(m.feature_families) == {"xfeat", "orb"}
    st = m.feature_store("orb")
    assert st.descriptors.dtype == np.uint8 and st.n_views == m.n_views
    files = m.manifest["files"]  # the new store's files are recorded with the others, and check out
    assert {k for k in files if k.startswith("features/orb/")} == {f"features/orb/{p.name}"
                                                                 for p in (m2 / "features" / "orb").iterdir()}
    assert {k for k in files if k.startswith("features/xfeat/")}  # the old family's entries kept
    from meshloc.mapping import check_map_files

    assert check_map_files(m2, m.manifest, verify=True) == len(files)
    again = CliRunner().invoke(app, ["map", "add-features", str(m2), "--family", "orb", "--no-progress"])
    assert again.exit_code == 2 and "already stores" in again.output


def test_dask_localization_equals_single_process(world, tmp_path):
    from meshloc.datasets.results import read_results
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.run import localize_queries

    ds, map_dir, _ = world
    cfg = config_from_preset("city", threads=1, max_keypoints=1024, refine={"min_inliers": 20})
    one = localize_queries(map_dir, cfg, ds, tmp_path / "one", workers=0, progress=False)
    two = localize_queries(map_dir, cfg, ds, tmp_path / "two", workers=2, progress=False)
    assert [r.name for r in one] == [r.name for r in two]
    for a, b in zip(one, two):
        assert (a.status, a.reason, a.n_inliers, a.init_view_id) == (b.status, b.reason, b.n_inliers, b.init_view_id)
        if a.pose is not None:
            assert np.allclose(a.pose.R, b.pose.R, atol=1e-12) and np.allclose(a.pose.t, b.pose.t, atol=1e-9)
    assert sum(r.status == "ok" for r in one) >= 5
    # the folders say the same, but for the times and who ran them
    assert (tmp_path / "one" / "poses.txt").read_text() == (tmp_path / "two" / "poses.txt").read_text()
    assert [r.name for r in read_results(tmp_path / "two")] == [r.name for r in one]


def test_the_first_round_reuses_lfr_matches_with_identical_results(world, tmp_path, monkeypatch):
    """LFr's full-matcher matches of the chosen view are the stored round's: passing them on
    saves one match per query and changes nothing."""
    from meshloc.localization import localizer as localizer_mod
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset

    ds, map_dir, _ = world
    cfg = config_from_preset("city", threads=1, max_keypoints=1024, refine={"min_inliers": 20})
    got, calls = {}, {}
    real_refine = localizer_mod.refine_pose
    for reuse in (True, False):
        if not reuse:
            monkeypatch.setattr(localizer_mod, "refine_pose",
                                lambda *a, **k: real_refine(*a, **{**k, "stored_matches": None}))
        with Localizer.from_map(map_dir, cfg) as loc:
            n = [0]
            full = loc.matcher.match_features
            loc.matcher.match_features = lambda *a, **k: (n.__setitem__(0, n[0] + 1), full(*a, **k))[1]
            res = localize_dataset(loc, ds, tmp_path / str(reuse), progress=False)
        got[reuse], calls[reuse] = res, n[0]
    refined = sum(r.status == "ok" or (r.reason or "").startswith(("too few inliers", "reprojection")) for r in got[True])
    assert refined >= 5
    assert [(r.name, r.status, r.n_inliers) for r in got[True]] == [(r.name, r.status, r.n_inliers) for r in got[False]]
    for a, b in zip(got[True], got[False]):
        if a.pose is not None:
            assert np.allclose(a.pose.matrix, b.pose.matrix)
    assert calls[False] - calls[True] >= refined  # one match fewer per query whose first round ran
