"""The synthetic city generator: determinism, OSM output, dataset validity, GT/image agreement,
the prior error model, and the query-vs-map gap. Small cities (2x2 blocks, few small queries)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from meshloc.errors import InputError
from meshloc.synth import CityParams, build_city, generate_city_dataset
from meshloc.synth.layout import make_layout
from meshloc.synth.osm import OsmNode, OsmWay, osm_xml
from meshloc.synth.params import PriorModel
from meshloc.synth.queries import sample_prior_errors

TEXT_FILES = ("queries.txt", "gt_poses.txt", "priors.csv", "roads.osm", "meta/queries.csv", "dataset.json")


def small(seed: int, **kw) -> CityParams:
    base = dict(seed=seed, size=2, n_queries=6, image_width=192, texture_ppm=8.0, ground_ppm=5.0)
    base.update(kw)
    return CityParams(**base)


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    a = generate_city_dataset(root / "a", small(3))
    a2 = generate_city_dataset(root / "a2", small(3))
    b = generate_city_dataset(root / "b", small(4))
    return {"a": a.root, "a2": a2.root, "b": b.root}


# ---------------------------------------------------------------------------- determinism
def test_same_seed_gives_byte_identical_files(sets):
    for name in TEXT_FILES:
        assert (sets["a"] / name).read_bytes() == (sets["a2"] / name).read_bytes(), name
    imgs = sorted(p.name for p in (sets["a"] / "queries").iterdir())
    assert imgs == sorted(p.name for p in (sets["a2"] / "queries").iterdir())
    for n in imgs:
        assert (sets["a"] / "queries" / n).read_bytes() == (sets["a2"] / "queries" / n).read_bytes(), n


def test_different_seed_gives_different_city_and_queries(sets):
    for name in ("gt_poses.txt", "priors.csv", "roads.osm", "queries.txt"):
        assert (sets["a"] / name).read_bytes() != (sets["b"] / name).read_bytes(), name


def test_layout_does_not_depend_on_the_number_of_queries():
    la, lb = make_layout(small(5, n_queries=2)), make_layout(small(5, n_queries=9))
    assert len(la.buildings) == len(lb.buildings) > 0
    for x, y in zip(la.buildings, lb.buildings):
        np.testing.assert_array_equal(x.footprint, y.footprint)
        assert x.height == y.height


def test_reuse_refuse_and_overwrite(tmp_path):
    p = CityParams(seed=2, size=1, n_queries=2, image_width=128, texture_ppm=6.0, ground_ppm=4.0)
    out = tmp_path / "c"
    runner = CliRunner()
    from meshloc.cli import app

    args = ["synth", "city", "--out", str(out), "--seed", "2", "--size", "1", "--queries", "2", "--width", "128",
            "--texture-ppm", "6"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output
    marker = json.loads((out / ".meshloc-synth.json").read_text())  # what lets --overwrite touch the folder
    assert marker["params"]["seed"] == 2 and marker["generator_version"]
    assert marker["digest"] == json.loads((out / "meta" / "params.json").read_text())["digest"]
    stamp = (out / "gt_poses.txt").stat().st_mtime_ns
    r = runner.invoke(app, args)  # same parameters: reused, nothing rewritten
    assert r.exit_code == 0 and "reusing" in r.output
    assert (out / "gt_poses.txt").stat().st_mtime_ns == stamp
    # other parameters: refused with a one-line error, then replaced with --overwrite
    r = runner.invoke(app, args[:-5] + ["3", "--width", "128", "--texture-ppm", "6"])
    assert r.exit_code == 2 and "--overwrite" in r.output
    with pytest.raises(InputError, match="other parameters"):
        generate_city_dataset(out, CityParams(seed=2, size=1, n_queries=3, image_width=128, texture_ppm=6.0,
                                              ground_ppm=3.5))
    (out / "unrelated.txt").write_text("keep me")
    res = generate_city_dataset(out, CityParams(seed=2, size=1, n_queries=3, image_width=128, texture_ppm=6.0,
                                                ground_ppm=3.5), overwrite=True)
    assert not res.reused and len((out / "queries.txt").read_text().splitlines()) == 3
    assert (out / "unrelated.txt").read_text() == "keep me"  # overwrite removes only what it writes
    assert json.loads((out / ".meshloc-synth.json").read_text())["params"]["n_queries"] == 3
    assert json.loads((out / "meta" / "params.json").read_text())["params"]["n_queries"] == 3
    assert p.digest() != CityParams(seed=2, size=1, n_queries=3).digest()


# ---------------------------------------------------------------------------- roads.osm
def test_osm_loads_with_osmnx_and_nodes_lie_on_the_centrelines(sets):
    import osmnx as ox
    import pyproj

    path = sets["a"] / "roads.osm"
    G = ox.graph_from_xml(path, simplify=False, retain_all=True)
    layout = make_layout(small(3))
    net = layout.network
    info = json.loads((sets["a"] / "dataset.json").read_text())
    # an independent projection (pyproj directly, not meshloc.geometry.geo) back to the local frame
    to_utm = pyproj.Transformer.from_crs("EPSG:4326", info["crs"], always_xy=True)
    ids = list(G.nodes)
    lon = np.array([G.nodes[n]["x"] for n in ids])
    lat = np.array([G.nodes[n]["y"] for n in ids])
    x, y = to_utm.transform(lon, lat)
    local = np.column_stack([x - info["origin"][0], y - info["origin"][1]])
    d = net.distance_to_centreline(local)
    assert d.max() < 0.01, d.max()
    # every generated node is there, where it was generated
    assert set(ids) == set(net.node_xy)
    for n, p in zip(ids, local):
        np.testing.assert_allclose(p, net.node_xy[n], atol=0.01)
    # ways: consecutive nodes are edges; intersections are shared nodes
    und = G.to_undirected()
    for st in net.streets:
        for u, v in zip(st.nodes[:-1], st.nodes[1:]):
            assert und.has_edge(u, v), (st.name, u, v)
    assert max(dict(und.degree()).values()) >= 4  # a grid crossing: four edges meet
    classes = {d["highway"] for _, _, d in G.edges(data=True)}
    assert classes == {"residential", "primary", "footway"}
    # meshloc's own road loader sees the same total length as the generator
    from meshloc.mapping.roads import load_roads

    roads = load_roads(path, info["crs"], info["origin"])
    assert roads.total_length_m == pytest.approx(net.total_length_m, abs=0.05)


def test_osm_writer_escapes_and_checks_references(tmp_path):
    import osmnx as ox

    nodes = [OsmNode(1, 52.5, 13.4), OsmNode(2, 52.5005, 13.4), OsmNode(3, 52.5005, 13.401)]
    ways = [OsmWay(7, (1, 2, 3), {"highway": "residential", "name": 'A & "B" <C>'})]
    text = osm_xml(nodes, ways)
    assert "&amp;" in text and "&lt;C&gt;" in text
    (tmp_path / "r.osm").write_text(text)
    G = ox.graph_from_xml(tmp_path / "r.osm", simplify=False, retain_all=True)
    assert set(G.nodes) == {1, 2, 3}
    assert next(iter(G.edges(data=True)))[2]["name"] == 'A & "B" <C>'
    with pytest.raises(ValueError, match="unknown node 9"):
        osm_xml(nodes, [OsmWay(1, (1, 9))])
    with pytest.raises(ValueError, match="at least 2"):
        osm_xml(nodes, [OsmWay(1, (1,))])


# ---------------------------------------------------------------------------- the dataset
def _meta_rows(root: Path) -> dict[str, dict]:
    with open(root / "meta" / "queries.csv") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def test_dataset_loads_validates_and_priors_match_the_error_record(sets):
    from meshloc.datasets import Dataset

    ds = Dataset.load(sets["a"])
    assert ds.validate() == []
    assert ds.info.kind == "outdoor" and ds.info.crs == "EPSG:32633" and ds.info.roads == "roads.osm"
    assert ds.info.source == "meshloc synth city seed 3"
    assert len(ds.queries) == 6 and set(ds.gt) == set(ds.priors) == set(ds.names)
    rows = _meta_rows(sets["a"])
    for q in ds.queries:
        assert q.camera.model == "PINHOLE" and q.camera.width <= 192
        assert 50 - 0.5 <= q.camera.hfov_deg <= 75 + 0.5
        g = ds.gt[q.name]
        yaw, pitch, roll = g.yaw_pitch_roll
        assert 1.4 <= g.center[2] <= 1.9 and abs(pitch) <= 10 + 1e-6 and abs(roll) <= 5 + 1e-6
        pr = ds.priors[q.name]
        # the prior, read back through lat/lon, is off by exactly the recorded error
        err = pr.local_xyz - g.center
        assert np.hypot(err[0], err[1]) == pytest.approx(float(rows[q.name]["prior_error_h_m"]), abs=0.01)
        assert err[2] == pytest.approx(float(rows[q.name]["prior_error_v_m"]), abs=0.01)
        if pr.heading_deg is not None:
            # heading is from true north: back in the grid frame the error is the recorded one
            dyaw = (pr.local_yaw_deg - yaw + 180) % 360 - 180
            assert dyaw == pytest.approx(float(rows[q.name]["heading_error_deg"]), abs=0.02)
        assert pr.h_acc_m > 0 and pr.v_acc_m > pr.h_acc_m
    # hard queries are listed in the notes file only, and really are far from the streets
    hard = [ln.split() for ln in (sets["a"] / "meta" / "hard_queries.txt").read_text().splitlines()
            if ln and not ln.startswith("#")]
    assert len(hard) == round(6 * CityParams().hard_fraction)
    for name, cat, dist in hard:
        assert name in ds.names and cat in ("courtyard", "outside") and float(dist) >= 12.0
    assert (sets["a"] / "meta" / "overview.png").stat().st_size > 10_000


def _edges(img: np.ndarray) -> np.ndarray:
    g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    g = cv2.GaussianBlur(g, (0, 0), 1.5)
    return np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum() + 1e-12))


def test_gt_poses_agree_with_the_images(sets):
    """The map rendered at the GT pose matches the query's edges better than 2 m or 10 deg off."""
    import renderers
    from meshloc.datasets import Dataset
    from meshloc.meshes.io import load_dataset_scene
    from meshloc.geometry.pose import Pose, yaw_pitch_roll_to_R

    ds = Dataset.load(sets["a"])
    scene = load_dataset_scene(sets["a"])
    r = renderers.create("embree", scene)
    wins, margins = 0, []
    for q in ds.queries:
        img = cv2.cvtColor(cv2.imread(str(q.image_path)), cv2.COLOR_BGR2RGB)
        e_q = _edges(img)
        gt = ds.gt[q.name]
        yaw, pitch, roll = gt.yaw_pitch_roll
        right = gt.R[0]  # the camera's x axis in the world: a sideways step
        shifted = Pose.from_center(gt.R, gt.center + 2.0 * right)
        rotated = Pose.from_center(yaw_pitch_roll_to_R(yaw + 10, pitch, roll), gt.center)
        s = [_ncc(e_q, _edges(r.render(q.camera, pose).rgb)) for pose in (gt, shifted, rotated)]
        wins += s[0] > max(s[1:])
        margins.append(s[0] - max(s[1:]))
    assert wins >= len(ds.queries) - 1, margins
    assert np.median(margins) > 0.05, margins


def test_query_scene_is_richer_than_the_map(sets):
    from meshloc.meshes.io import load_dataset_scene
    from meshloc.synth import BUILDING_LABELS

    p = small(3)
    city = build_city(p)
    q, m = city.query_scene, city.map_scene
    labels = set(np.unique(q.face_labels).tolist())
    assert {5, 6}.issubset(labels) and set(BUILDING_LABELS).issubset(labels)  # cars, people, buildings
    assert m.n_faces < q.n_faces and not m.has_labels
    qp = {pt.name: pt for pt in q.parts}
    for pt in m.parts:
        if pt.name.startswith("building_"):
            tq = qp[pt.name].texture
            ratio = pt.texture.shape[1] / tq.shape[1]
            assert ratio == pytest.approx(p.map_texture_scale, abs=0.02)
            np.testing.assert_array_equal(pt.vertices, qp[pt.name].vertices)  # same walls, same place
    assert not any(n in {pt.name for pt in m.parts} for n in ("cars", "pedestrians", "details"))
    # the written GLB is the map scene: same triangles and textures, in the same local frame
    loaded = load_dataset_scene(sets["a"])
    assert loaded.n_faces == m.n_faces
    assert sorted(pt.texture.shape for pt in loaded.parts) == sorted(pt.texture.shape for pt in m.parts)
    np.testing.assert_allclose(loaded.bounds, m.bounds, atol=1e-4)
    np.testing.assert_array_equal(loaded.origin, np.asarray(p.origin))


# ---------------------------------------------------------------------------- priors
def test_prior_error_model_statistics():
    model = PriorModel()
    e = sample_prior_errors(model, np.random.default_rng(0), 20000)
    h = e.horizontal
    assert 2.0 <= np.median(h) <= 5.0
    # the heavy tail: ~tail_prob beyond 8 m (a 2.5 m Gaussian core alone gives 0.6 %)
    assert (h > 8).mean() == pytest.approx(model.tail_prob + 0.85 * np.exp(-64 / (2 * 2.5**2)), abs=0.01)
    assert h.max() <= model.tail_max_m + 1e-9 and (h > 15).any()
    core = e.dxy[~e.tail]
    assert core.std(axis=0) == pytest.approx([model.sigma_h_m] * 2, rel=0.03)
    assert e.dz.std() == pytest.approx(model.sigma_v_m, rel=0.03)
    assert e.has_heading.mean() == pytest.approx(model.heading_prob, abs=0.015)
    assert e.heading_err[e.has_heading].std() == pytest.approx(model.heading_sigma_deg, rel=0.03)
    assert np.all(e.heading_err[~e.has_heading] == 0)
    # the receiver is over-confident in the tail: its claim explains far less than the error
    assert np.median(h[e.tail] / e.h_acc[e.tail]) > 2 * np.median(h[~e.tail] / e.h_acc[~e.tail])
    np.testing.assert_allclose(e.v_acc, e.h_acc * model.claimed_v_ratio)


def test_ground_has_no_holes_and_scenes_share_the_frame():
    """Vertical rays over the whole ground extent hit something, in both scenes (tiles seamless)."""
    from renderers.raycast import RayCaster

    city = build_city(small(6))
    lo, hi = city.query_scene.bounds[:, :2]
    xs, ys = np.meshgrid(np.linspace(lo[0] + 0.01, hi[0] - 0.01, 90), np.linspace(lo[1] + 0.01, hi[1] - 0.01, 90))
    # include the exact tile seams, where a gap would show
    ground = [pt for pt in city.query_scene.parts if pt.name.startswith("ground_")]
    seams_x = np.unique(np.concatenate([np.unique(pt.vertices[:, 0]) for pt in ground]))
    sx, sy = np.meshgrid(seams_x, np.linspace(lo[1] + 20, hi[1] - 20, 25))
    xy = np.concatenate([np.column_stack([xs.ravel(), ys.ravel()]), np.column_stack([sx.ravel(), sy.ravel()])])
    origins = np.column_stack([xy, np.full(len(xy), 100.0)])
    down = np.tile([0.0, 0.0, -1.0], (len(xy), 1))
    for scene in (city.query_scene, city.map_scene):
        t, fid = RayCaster(scene).cast(origins, down)
        assert np.all(np.isfinite(t)), int(np.sum(~np.isfinite(t)))
        assert np.all(t <= 100.0 + 1e-6)  # nothing below the ground plane z = 0
    np.testing.assert_allclose(city.map_scene.bounds[:, :2], city.query_scene.bounds[:, :2], atol=1e-4)
