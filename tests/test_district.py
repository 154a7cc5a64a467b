"""The district-sized synthetic city (CityParams.detail_m, artefacts): dense, tile-sized parts, a map
mesh with photogrammetry artefacts and labelled vegetation; the classic city unchanged."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

import renderers
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.meshes.io import load_scene
from meshloc.synth import CityParams, build_city
from meshloc.synth.district import CELL_M, crop_texture, split_by_cells
from meshloc.synth.export import export_city_mesh

TINY = dict(seed=1, size=1, n_queries=2, image_width=128, texture_ppm=4.0, ground_ppm=2.5, map_texture_scale=0.25)


@pytest.fixture(scope="module")
def district():
    return build_city(CityParams(**TINY, detail_m=1.0, artefacts=True))


@pytest.fixture(scope="module")
def classic():
    return build_city(CityParams(**TINY))


def scene_hash(scene) -> str:
    h = hashlib.sha256()
    for p in scene.parts:
        h.update(p.name.encode())
        for a in (p.vertices, p.faces, p.uv, p.texture, p.face_labels):
            if a is not None:
                h.update(a.tobytes())
    return h.hexdigest()


def test_the_classic_city_keeps_its_digest_and_the_district_is_deterministic(district):
    assert "detail_m" not in CityParams().to_json() and "artefacts" not in CityParams().to_json()
    assert CityParams(detail_m=0.5).digest() != CityParams().digest()
    assert CityParams.from_json(CityParams(detail_m=0.5, artefacts=True).to_json()).detail_m == 0.5
    again = build_city(CityParams(**TINY, detail_m=1.0, artefacts=True))
    assert scene_hash(again.map_scene) == scene_hash(district.map_scene)
    assert scene_hash(again.query_scene) == scene_hash(district.query_scene)
    with pytest.raises(ValueError, match="detail_m"):
        CityParams(detail_m=0.0)


def test_detail_densifies_and_cuts_parts_to_tiles(district, classic):
    assert district.query_scene.n_faces > 10 * classic.query_scene.n_faces  # 1 m cells (a district: 0.5 m)
    for scene in (district.query_scene, district.map_scene):
        extent = max(float(np.ptp(p.vertices[:, :2], axis=0).max()) for p in scene.parts)
        assert extent <= CELL_M + 4.0  # a cell plus the faces that straddle its edge
    # same layout, same footprint of the city
    np.testing.assert_allclose(district.query_scene.bounds[:, :2], classic.query_scene.bounds[:, :2], atol=1e-6)


def test_map_artefacts_melt_hole_and_label(district):
    q = {p.name: p for p in district.query_scene.parts}
    m = {p.name: p for p in district.map_scene.parts}
    b = district.layout.buildings[0]
    qa, ma = q["building_000"], m["building_000"]
    walls = [k for k in q if k.startswith("building_")]
    assert sum(m[k].n_faces for k in walls) < sum(q[k].n_faces for k in walls)  # holes
    assert all(m[k].n_faces <= q[k].n_faces for k in walls)
    # melt: the roof line sags by ~0.25 m and pulls in; mid-wall vertices move by the noise only
    assert ma.vertices[:, 2].max() < b.height - 0.15
    top = np.abs(qa.vertices[:, 2] - b.height) < 1e-6
    assert top.any()
    # vegetation: blobs with the tree label, no trunks (the query's cylinders are gone)
    veg = [p for p in district.map_scene.parts if p.name.split("@")[0] == "trees"]
    assert veg and all(np.all(p.face_labels == 3) for p in veg)
    n_trees = len(district.layout.trees)
    assert sum(p.n_faces for p in veg) == n_trees * 2 * 6 * 3  # one 6 x 4 ellipsoid each
    labels = district.map_scene.face_labels
    assert {0, 1, 2, 3} <= set(np.unique(labels).tolist())
    # the clean query scene is not melted: its roofs are flat at the building heights
    assert abs(qa.vertices[:, 2].max() - b.height) < 1e-6


def test_texture_crops_sample_the_same_colours():
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 255, (64, 96, 3), np.uint8)
    uv = rng.uniform([0.2, 0.3], [0.5, 0.6], (50, 2)).astype(np.float32)
    new_uv, crop = crop_texture(uv, tex)
    assert crop.shape[0] < 64 and crop.shape[1] < 96
    from renderers.sampling import texture_lookup

    np.testing.assert_array_equal(texture_lookup(tex, uv.astype(np.float64)),
                                  texture_lookup(crop, new_uv.astype(np.float64)))


def test_split_parts_render_like_the_whole(classic):
    from meshloc.geometry.scene import MeshScene
    from meshloc.synth.meshes import PartBuilder

    strip = max(classic.map_scene.parts, key=lambda p: np.ptp(p.vertices[:, 0]))  # a textured field strip
    pb = PartBuilder(0)
    lo, hi = strip.vertices.min(0), strip.vertices.max(0)
    pb.grid([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]], (0, 0, 1, 1), 40, 6)
    ground = pb.build("field", strip.texture)
    pieces = split_by_cells(ground, 16.0)
    assert len(pieces) > 2 and sum(p.n_faces for p in pieces) == ground.n_faces
    cam = Camera.from_colmap("PINHOLE 160 120 138.6 138.6 80 60")
    c = ground.vertices.mean(0) + [0, 0, 20.0]
    pose = Pose.from_yaw_pitch(c, 0.0, -60.0)
    a = renderers.create("embree", MeshScene([ground])).render(cam, pose)
    b = renderers.create("embree", MeshScene(pieces)).render(cam, pose)
    assert a.mask.mean() > 0.3 and np.array_equal(a.mask, b.mask) and np.abs(a.depth - b.depth).max() < 1e-4


def test_a_district_reads_back_from_3d_tiles_and_cityjson(district, tmp_path):
    """The readers end to end on the same city: face counts, depth, and CityJSON's labels."""
    cam = Camera.from_colmap("PINHOLE 160 120 138.6 138.6 80 60")
    p = district.params
    ref = renderers.create("embree", district.map_scene)
    poses = [Pose.from_yaw_pitch(np.array([x, y, 1.6]), yaw, 0.0) for x, y, yaw in ((0, 0, 30), (-20, 15, 200))]
    for fmt in ("3dtiles", "cityjson"):
        scene = load_scene(tmp_path / export_city_mesh(district, tmp_path, fmt), origin=p.origin, crs=p.crs)
        assert scene.n_faces == district.map_scene.n_faces
        r = renderers.create("embree", scene)
        for pose in poses:
            a, b = ref.render(cam, pose), r.render(cam, pose)
            hit = a.mask & b.mask
            assert hit.mean() > 0.5 and (a.mask != b.mask).mean() < 0.002
            assert np.abs(a.depth - b.depth)[hit].max() < 0.01, fmt
        if fmt == "cityjson":  # vegetation 3, roofs 1, walls 2, ground 0: the city's own ids
            got = np.unique(scene.face_labels, return_counts=True)
            want = np.unique(district.map_scene.face_labels, return_counts=True)
            assert got[0].tolist() == want[0].tolist() and got[1].tolist() == want[1].tolist()


def test_cli_writes_a_district_as_3d_tiles(tmp_path):
    import json

    from typer.testing import CliRunner

    from meshloc.cli import app

    out = tmp_path / "d"
    r = CliRunner().invoke(app, ["synth", "city", "--out", str(out), "--seed", "4", "--size", "1", "--queries", "1",
                                 "--width", "96", "--texture-ppm", "3", "--detail", "2", "--artefacts",
                                 "--format", "3dtiles"])
    assert r.exit_code == 0, r.output
    rec = json.loads((out / "meta" / "params.json").read_text())
    assert rec["params"]["detail_m"] == 2.0 and rec["params"]["artefacts"] is True
    assert len(list((out / "mesh" / "tiles" / "tiles").glob("*.glb"))) >= 4
    bad = CliRunner().invoke(app, ["synth", "city", "--out", str(tmp_path / "e"), "--detail", "0.01"])
    assert bad.exit_code == 2
