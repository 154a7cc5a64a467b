"""Streaming by distance (meshloc.meshes.tiled): streamed renders equal full renders, the memory
cap holds along a path across many tiles, LOD follows the screen-space-error rule."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import renderers
from meshloc.errors import InputError
from meshloc.geometry.camera import Camera
from meshloc.geometry.geo import GeoFrame
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.meshes.io import load_scene, save_scene
from meshloc.meshes.tiled import INDEX_NAME, TiledScene, open_tiles, parse_bytes

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_tiles3d import _box, glb, write_json  # noqa: E402  (tests/ is on sys.path under pytest)

CAM = Camera.from_colmap("PINHOLE 160 120 138.6 138.6 80 60")


@pytest.fixture(scope="module")
def city(tmp_path_factory):
    """The synthetic city (size 2) as 3D Tiles of 24 m cells: ECEF root, 13 tiles (one per part centre)."""
    from meshloc.meshes.tiles3d_write import save_tileset
    from meshloc.synth import CityParams, build_city

    p = CityParams(seed=2, size=2, n_queries=2, image_width=128, texture_ppm=4.0, ground_ppm=2.5,
                   map_texture_scale=0.25)
    c = build_city(p)
    path = save_tileset(c.map_scene, tmp_path_factory.mktemp("tiles"), tile_size_m=24.0)
    frame = GeoFrame(p.crs, np.asarray(p.origin))
    return path, frame, load_scene(path, origin=frame.origin, crs=frame.crs), c


def _pose(c, yaw):
    return Pose.from_yaw_pitch(np.asarray(c, np.float64), float(yaw), -5.0)


STREET_POSES = [((0.0, 0.0, 1.6), 0), ((25.0, -4.0, 1.6), 90), ((-40.0, 30.0, 1.6), 200), ((5.0, 52.0, 1.6), 300),
                ((-60.0, -55.0, 8.0), 45)]


def test_streamed_depth_matches_the_fully_loaded_scene(city):
    path, frame, full, _ = city
    rf = renderers.create("embree", full)
    ts = TiledScene.open([path], frame, radius_m=60.0)
    assert len(ts.tree.tiles) > 10
    for c, yaw in STREET_POSES:
        pose = _pose(c, yaw)
        a = rf.render(CAM, pose)
        near = ts.scene_near(c, CAM)
        assert 0 < near.n_faces < full.n_faces  # a radius of 60 m leaves tiles out
        b = renderers.create("embree", near).render(CAM, pose)
        # what lies within the radius is drawn exactly; beyond it the streamed scene may show sky
        dist = np.linalg.norm(a.points_world(CAM, pose) - np.asarray(c), axis=-1)
        close = a.mask & (dist < 60.0)
        assert close.mean() > 0.3 and not (b.mask & ~a.mask).any()
        assert np.abs(a.depth - b.depth)[close].max() < 0.01
        # a radius holding the whole city gives the full render
        whole = renderers.create("embree", ts.scene_near(c, CAM, radius_m=2000.0)).render(CAM, pose)
        assert np.array_equal(whole.mask, a.mask) and np.abs(whole.depth - a.depth).max() < 0.01


def test_a_box_selection_serves_every_camera_inside_it(city):
    path, frame, full, _ = city
    ts = TiledScene.open([path], frame, radius_m=40.0)
    box = ts.select([-10, -10, 0], [10, 10, 3])
    for c in ([-10, -10, 0], [10, 10, 3], [0, 5, 1.6], [-10, 10, 3]):
        assert set(ts.select(c).tiles) <= set(box.tiles)
    assert len(ts.select([0, 0, 1.6]).tiles) < len(box.tiles) <= len(ts.select([0, 0, 1.6], radius_m=60.0).tiles)


def test_resident_bytes_stay_under_the_cap_along_a_path(city):
    path, frame, full, _ = city
    everything = TiledScene.open([path], frame, radius_m=5000.0)
    everything.scene_near([0, 0, 0])
    total = everything.resident_bytes
    cap = int(total * 0.6)  # the field ring quads are most of the bytes: two of them fit, not four
    ts = TiledScene.open([path], frame, radius_m=30.0, memory_cap_bytes=cap)
    seen: set[int] = set()
    for x in np.linspace(-95, 95, 40):  # a diagonal street walk through the whole city
        c = [x, 0.8 * x, 1.6]
        scene = ts.scene_near(c)
        seen |= set(ts.select(c).tiles)
        assert scene.n_faces > 0 and ts.resident_bytes <= cap
    assert len(seen) >= 12 and ts.stats.evictions > 0 and ts.stats.peak_bytes <= cap
    assert ts.stats.hits > ts.stats.loads  # neighbouring steps share tiles
    # a cap the nearest tiles cannot fit in is one clear error
    tiny = TiledScene.open([path], frame, radius_m=30.0, memory_cap_bytes=1000)
    with pytest.raises(InputError, match="over the mesh memory cap"):
        tiny.scene_near([0, 0, 1.6])


def test_the_tiles_own_casters_trace_like_one_caster_over_their_union(city):
    """TiledCaster (each tile's BVH, rays culled by azimuth, slope and distance) against one
    RayCaster over the selection's faces: the same face and t for every ray, with the camera
    inside a tile, above every tile and outside the city, through a panorama (every azimuth,
    straight up and down) and a pinhole, and for many origins at once."""
    from renderers.camera import CameraModel
    from renderers.raycast import RayCaster

    path, frame, full, _ = city
    ts = TiledScene.open([path], frame, radius_m=5000.0)
    pano = CameraModel.of(Camera.from_colmap("EQUIRECTANGULAR 180 90"))
    pin = CameraModel.of(CAM)
    for c, yaw in [*STREET_POSES, ((3.0, 4.0, 60.0), 10), ((135.0, -125.0, 10.0), 313)]:
        sel = ts.select(c)
        one, tiled = RayCaster(ts.scene_for(sel)), ts.caster_for(sel)
        assert len(tiled.casters) == len(sel) > 10 and tiled.n_faces == one.n_faces
        pose = _pose(c, yaw)
        for cam in (pano, pin):
            rays = cam.rays().reshape(-1, 3)
            dirs = (rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ pose.R
            a, b = one.intersect(pose.center[None], dirs), tiled.intersect(pose.center, dirs)
            assert a.hit.sum() > 50 and np.array_equal(a.face_id, b.face_id)
            assert np.array_equal(a.t[a.hit], b.t[a.hit]) and np.array_equal(a.bary[a.hit], b.bary[a.hit])
    rng = np.random.default_rng(0)
    origins = np.column_stack([rng.uniform(-90, 90, (300, 2)), rng.uniform(0.5, 30, 300)])
    dirs = rng.normal(size=(300, 3))
    a, b = one.cast(origins, dirs), tiled.cast(origins, dirs)
    assert np.array_equal(a[1], b[1]) and np.isfinite(a[0]).mean() > 0.3
    assert np.array_equal(tiled.normals, one.normals)
    # a renderer traces a caster it is given, and refuses one of other faces
    r = renderers.create("embree", ts.scene_for(sel), caster=tiled)
    assert np.array_equal(r.render(CAM, pose).depth, renderers.create("embree", ts.scene_for(sel)).render(CAM, pose).depth)
    with pytest.raises(ValueError, match="faces"):
        renderers.create("embree", MeshScene([full.parts[0]]), caster=tiled)


def test_tiled_caster_culling_never_drops_a_hit_on_random_boxes():
    """Random clusters of triangles in boxes of every shape around and beside the camera, rays in
    every direction (some exactly vertical or horizontal): the front-to-back culling of
    TiledCaster finds exactly what one caster over all the triangles finds."""
    from renderers.raycast import RayCaster, TiledCaster

    rng = np.random.default_rng(7)
    for trial in range(6):
        parts = []
        for k in range(12):
            c = rng.uniform(-30, 30, 3) * [1, 1, 0.3]
            ext = rng.uniform(0.2, 12, 3)
            v = c + rng.uniform(-0.5, 0.5, (60, 3)) * ext
            parts.append(MeshPart(f"p{k}", v, rng.integers(0, 60, (40, 3))))
        casters = [RayCaster(MeshScene([p])) for p in parts]
        tiled, one = TiledCaster(casters), RayCaster(MeshScene([MeshPart(p.name, p.vertices, p.faces) for p in parts]))
        o = rng.uniform(-20, 20, 3) * [1, 1, 0.2]
        d = rng.normal(size=(20000, 3))
        d[:200, :2] = 0  # straight up and down
        d[200:400, 2] = 0  # level
        a, b = one.intersect(o[None], d), tiled.intersect(o, d)
        assert a.hit.sum() > 500
        assert np.array_equal(a.face_id, b.face_id), trial
        assert np.allclose(a.t[a.hit], b.t[a.hit], rtol=0, atol=1e-9)


def test_open3d_tile_casters_trace_like_one_open3d_caster(city):
    from renderers.raycast import RayCaster, open3d_available

    if not open3d_available():
        pytest.skip("open3d does not import here (open3d-cpu needs libusb-1.0)")
    path, frame, full, _ = city
    ts = TiledScene.open([path], frame, radius_m=5000.0)
    c, yaw = STREET_POSES[1]
    sel = ts.select(c)
    one, tiled = RayCaster(ts.scene_for(sel), engine="open3d"), ts.caster_for(sel, "open3d")
    assert all(k.engine == "open3d" for k in tiled.casters)
    pose = _pose(c, yaw)
    rays = _camera_rays(CAM) @ pose.R
    a, b = one.intersect(pose.center[None], rays), tiled.intersect(pose.center, rays)
    assert a.hit.mean() > 0.3 and np.array_equal(a.face_id, b.face_id)
    assert np.allclose(a.t[a.hit], b.t[a.hit], rtol=0, atol=1e-9)


def _camera_rays(cam):
    from renderers.camera import CameraModel

    return CameraModel.of(cam).rays().reshape(-1, 3)


def test_tile_casters_are_built_once_and_counted_under_the_cap(city):
    path, frame, full, _ = city
    everything = TiledScene.open([path], frame, radius_m=5000.0)
    everything.scene_near([0, 0, 0])
    per_face = 200.0
    cap = int((everything.resident_bytes + per_face * full.n_faces) * 0.75)
    ts = TiledScene.open([path], frame, radius_m=30.0, memory_cap_bytes=cap, overhead_per_face=per_face)
    for x in np.linspace(-95, 95, 40):
        c = [x, 0.8 * x, 1.6]
        sel = ts.select(c)
        tiled = ts.caster_for(sel)
        assert tiled.n_faces == ts.scene_for(sel).n_faces and ts.resident_bytes <= cap
        # every resident tile's bytes hold its caster's: the sum of the entries is what is resident
        assert set(ts._casters) <= set(ts._tiles)
        assert ts.resident_bytes == sum(e[1] for e in ts._tiles.values())
    assert ts.stats.evictions > 0 and ts.stats.peak_bytes <= cap
    assert len(ts._tiles) <= ts.stats.casters < ts.stats.loads + 1  # one build per load, none per selection


def _terrain_tiles(folder: Path, n: int = 6, size: float = 20.0) -> MeshScene:
    """A bumpy terrain cut into n x n PLY tiles with a box on every tile (a 'tile folder')."""
    import trimesh

    folder.mkdir(parents=True, exist_ok=True)
    parts = []
    for i in range(n):
        for j in range(n):
            x0, y0 = i * size, j * size
            g = np.linspace(0, size, 11)
            X, Y = np.meshgrid(x0 + g, y0 + g)
            Z = 0.5 * np.sin(X / 7.0) * np.cos(Y / 5.0)
            v = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
            idx = np.arange(121).reshape(11, 11)
            a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
            f = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
            box = trimesh.creation.box(extents=[4, 4, 3 + (i + j) % 4])
            bv = box.vertices + [x0 + 10, y0 + 10, 1.5 + ((i + j) % 4) / 2]
            verts, faces = np.vstack([v, bv]), np.vstack([f, box.faces + len(v)])
            part = MeshPart(f"t{i}_{j}", verts, faces, colors=np.full((len(verts), 3), 40 * i, np.uint8))
            save_scene(MeshScene([part]), folder / f"t{i}_{j}.ply")
            parts.append(part)
    return MeshScene(parts)


def test_a_tile_folder_streams_and_keeps_its_index(tmp_path, monkeypatch):
    folder = tmp_path / "tiles"
    _terrain_tiles(folder)
    frame = GeoFrame()
    full = load_scene(folder)
    tree = open_tiles(folder, frame)
    assert len(tree.tiles) == 36 and (folder / INDEX_NAME).is_file()
    rec = json.loads((folder / INDEX_NAME).read_text())["files"]["t2_3.ply"]
    np.testing.assert_allclose(rec["lo"][:2], [40, 60])
    np.testing.assert_allclose(rec["hi"][:2], [60, 80])
    # the index is reused (no file is loaded to find boxes again) until a file changes
    import meshloc.meshes.io as mio

    calls = []
    orig = mio.load_scene
    monkeypatch.setattr(mio, "load_scene", lambda *a, **k: calls.append(a) or orig(*a, **k))
    open_tiles(folder, frame)
    assert calls == []
    (folder / "t0_0.ply").touch()
    open_tiles(folder, frame)
    assert len(calls) == 1
    monkeypatch.undo()

    rf = renderers.create("embree", full)
    cap = 6 * max(p.vertices.nbytes + p.faces.nbytes + p.colors.nbytes for p in full.parts)
    ts = TiledScene(tree, memory_cap_bytes=cap, radius_m=12.0)
    for x in np.linspace(5, 115, 23):  # along the diagonal, across all six tile rows
        c = np.array([x, x, 6.0])
        pose = Pose.from_yaw_pitch(c, 45.0, -35.0)
        a = rf.render(CAM, pose)
        b = renderers.create("embree", ts.scene_near(c, CAM)).render(CAM, pose)
        close = a.mask & (np.linalg.norm(a.points_world(CAM, pose) - c, axis=-1) < 12.0)
        assert close.any() and np.abs(a.depth - b.depth)[close].max() < 0.01
        assert ts.resident_bytes <= cap
    assert ts.stats.loads >= 6 and ts.stats.evictions > 0


def test_level_of_detail_follows_the_screen_space_error(tmp_path):
    """A coarse root (error 8 m) over four fine children: fine near, coarse far, per focal length."""
    (tmp_path / "coarse.glb").write_bytes(glb(*_box(40.0), "coarse"))
    kids = []
    for k, (dx, dy) in enumerate([(-10, -10), (10, -10), (-10, 10), (10, 10)]):
        (tmp_path / f"fine{k}.glb").write_bytes(glb(*_box(18.0, (dx, dy, 0)), f"fine{k}"))
        kids.append({"boundingVolume": {"box": [dx, dy, 0, 10, 0, 0, 0, 10, 0, 0, 0, 20]}, "geometricError": 0,
                     "content": {"uri": f"fine{k}.glb"}})
    write_json(tmp_path / "tileset.json", {
        "asset": {"version": "1.1"}, "geometricError": 100,
        "root": {"boundingVolume": {"box": [0, 0, 0, 20, 0, 0, 0, 20, 0, 0, 0, 20]}, "geometricError": 8.0,
                 "refine": "REPLACE", "content": {"uri": "coarse.glb"}, "children": kids}})
    ts = TiledScene.open(tmp_path / "tileset.json", GeoFrame(), radius_m=10_000.0, max_screen_error_px=16.0)
    f = CAM.fx  # 138.6 px: the root projects to 16 px at 8 * 138.6 / 16 = 69.3 m from its box
    keys = lambda sel: [ts.tree.tiles[i].key for i in sel.tiles]  # noqa: E731
    assert keys(ts.select([0, 0, 0], camera=CAM)) == ["0.0", "0.1", "0.2", "0.3"]  # inside: finest
    assert keys(ts.select([20 + 60.0, 0, 0], camera=CAM)) == ["0.0", "0.1", "0.2", "0.3"]
    assert keys(ts.select([20 + 80.0, 0, 0], camera=CAM)) == ["0"]
    wide = Camera.from_colmap(f"PINHOLE 160 120 {f / 2} {f / 2} 80 60")  # half the focal: coarse from nearer
    assert keys(ts.select([20 + 40.0, 0, 0], camera=wide)) == ["0"]
    assert keys(ts.select([20 + 80.0, 0, 0])) == ["0.0", "0.1", "0.2", "0.3"]  # no camera: the finest
    far = ts.scene_near([500.0, 0, 0], CAM)
    assert [p.n_faces for p in far.parts] == [12]


def test_memory_sizes_parse():
    assert parse_bytes("4GiB") == 4 << 30 and parse_bytes("512 MiB") == 512 << 20 and parse_bytes("2GB") == 2_000_000_000
    assert parse_bytes("1e9") == 10**9 and parse_bytes(None) is None
    for bad in ("lots", "-1GiB", "4 parsecs"):
        with pytest.raises(InputError):
            parse_bytes(bad)
