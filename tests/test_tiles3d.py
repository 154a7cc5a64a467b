"""3D Tiles in (and the synthetic city out): tilesets written here with pygltflib (GLB), DracoPy
(Draco) and hand-packed b3dm headers, from known meshes whose ECEF coordinates come from pyproj
directly; read back by meshloc into the local frame."""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path

import numpy as np
import pygltflib
import pyproj
import pytest

from meshloc.errors import InputError
from meshloc.geometry.geo import GeoFrame
from meshloc.meshes.io import load_dataset_scene, load_scene, mesh_files
from meshloc.meshes.tiles3d import BoundingVolume, read_tile_index

CRS = "EPSG:32633"
ORIGIN = np.array([391000.0, 5820000.0, 34.0])
A = 6378137.0
E2 = 6.69437999014e-3  # WGS84 first eccentricity squared


# ---------------------------------------------------------------------------- independent writers
def geodetic_to_ecef(lat, lon, h):
    """The closed form (no PROJ): the reference for meshloc's ECEF conversions."""
    la, lo = np.radians(lat), np.radians(lon)
    N = A / np.sqrt(1 - E2 * np.sin(la) ** 2)
    return np.stack([(N + h) * np.cos(la) * np.cos(lo), (N + h) * np.cos(la) * np.sin(lo),
                     (N * (1 - E2) + h) * np.sin(la)], -1)


def local_to_ecef(local: np.ndarray) -> np.ndarray:
    """Local -> CRS -> WGS84 (pyproj) -> ECEF (pyproj): what a tileset of the map would hold."""
    crs = local + ORIGIN
    lon, lat = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True).transform(crs[:, 0], crs[:, 1])
    x, y, z = pyproj.Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True).transform(lon, lat, crs[:, 2])
    return np.column_stack([x, y, z])


def enu_frame(ecef0: np.ndarray) -> np.ndarray:
    """4x4 east-north-up -> ECEF at a point (geocentric-normal is close enough for a frame: any
    rotation is a valid tile transform; only the composition has to be right)."""
    x, y, z = ecef0
    lon, lat = np.arctan2(y, x), np.arctan2(z, np.hypot(x, y))
    T = np.eye(4)
    T[:3, 0] = [-np.sin(lon), np.cos(lon), 0]
    T[:3, 1] = [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)]
    T[:3, 2] = [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)]
    T[:3, 3] = ecef0
    return T


def to_gltf(p_zup: np.ndarray) -> np.ndarray:
    """z-up tile coordinates -> glTF's y-up (x, z, -y)."""
    return np.column_stack([p_zup[:, 0], p_zup[:, 2], -p_zup[:, 1]])


def glb(vertices: np.ndarray, faces: np.ndarray, name: str = "mesh", draco: bool = False,
        extensions: dict | None = None, required: tuple[str, ...] = ()) -> bytes:
    """A one-node GLB through pygltflib (positions as float32, as glTF stores them)."""
    v = np.ascontiguousarray(vertices, np.float32)
    f = np.ascontiguousarray(faces, np.uint32)
    pos_acc = pygltflib.Accessor(componentType=pygltflib.FLOAT, count=len(v), type=pygltflib.VEC3,
                                 max=v.max(0).tolist(), min=v.min(0).tolist())
    idx_acc = pygltflib.Accessor(componentType=pygltflib.UNSIGNED_INT, count=f.size, type=pygltflib.SCALAR)
    used = list(required)
    if draco:
        import DracoPy

        blob = DracoPy.encode(v, f, quantization_bits=20, preserve_order=True)
        pos_id = DracoPy.decode(blob).attributes[0]["unique_id"]
        views = [pygltflib.BufferView(buffer=0, byteOffset=0, byteLength=len(blob))]
        prim = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=1), indices=0, extensions={
            "KHR_draco_mesh_compression": {"bufferView": 0, "attributes": {"POSITION": pos_id}}})
        used.append("KHR_draco_mesh_compression")
        required = required + ("KHR_draco_mesh_compression",)
    else:
        ib, vb = f.tobytes(), v.tobytes()
        blob = ib + vb
        views = [pygltflib.BufferView(buffer=0, byteOffset=0, byteLength=len(ib)),
                 pygltflib.BufferView(buffer=0, byteOffset=len(ib), byteLength=len(vb))]
        idx_acc.bufferView, pos_acc.bufferView = 0, 1
        prim = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=1), indices=0)
    g = pygltflib.GLTF2(scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(mesh=0, name=name)],
                        meshes=[pygltflib.Mesh(primitives=[prim], name=name)], accessors=[idx_acc, pos_acc],
                        bufferViews=views, buffers=[pygltflib.Buffer(byteLength=len(blob))],
                        extensionsUsed=used, extensionsRequired=list(required), extensions=extensions or {})
    g.set_binary_blob(blob)
    return b"".join(g.save_to_bytes())


def b3dm(glb_bytes: bytes, feature_table: dict | None = None, feature_binary: bytes = b"") -> bytes:
    """A b3dm (3D Tiles 1.0) by its spec: 28-byte header, feature table (8-byte aligned), GLB."""
    ftj = json.dumps(feature_table or {"BATCH_LENGTH": 0}).encode()
    ftj += b" " * (-(28 + len(ftj)) % 8)
    ftb = feature_binary + b"\0" * (-len(feature_binary) % 8)
    body = ftj + ftb + glb_bytes
    return struct.pack("<4s6I", b"b3dm", 1, 28 + len(body), len(ftj), len(ftb), 0, 0) + body


def col_major(T: np.ndarray) -> list[float]:
    return [float(x) for x in T.T.ravel()]


def write_json(path: Path, obj) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))
    return path


def house(centre, size=(12.0, 8.0, 6.0)) -> tuple[np.ndarray, np.ndarray]:
    """A closed box with a pitched roof (10 vertices, 16 triangles), in local coordinates."""
    import trimesh

    m = trimesh.creation.box(extents=size)
    v = np.vstack([m.vertices, [[-size[0] / 2, 0, size[2] / 2 + 3], [size[0] / 2, 0, size[2] / 2 + 3]]])
    f = np.vstack([m.faces, [[8, 9, 0]], [[9, 8, 1]]])
    return v + np.asarray(centre, np.float64) + [0, 0, size[2] / 2], f


# ---------------------------------------------------------------------------- the georeferenced chain
@pytest.fixture(scope="module")
def city_tileset(tmp_path_factory):
    """tileset.json: root ENU transform + region; a b3dm child (translation, RTC_CENTER in the
    feature table, sphere) and a GLB child (CESIUM_RTC, box), both against pyproj's ECEF."""
    root = tmp_path_factory.mktemp("ts")
    meshes = {"a": house((30.0, -20.0, 2.0)), "b": house((-45.0, 60.0, 0.5), (20.0, 10.0, 15.0))}
    ecef = {k: local_to_ecef(v) for k, (v, _) in meshes.items()}
    R = enu_frame(local_to_ecef(np.zeros((1, 3)))[0] + [3.0, -2.0, 1.0])
    inv = np.linalg.inv(R)
    enu = {k: e @ inv[:3, :3].T + inv[:3, 3] for k, e in ecef.items()}
    children = []
    # a: b3dm, child translation, RTC_CENTER (JSON, in the z-up child frame)
    tA, rtcA = np.array([25.0, -15.0, 0.0]), np.array([5.25, -4.5, 7.0])
    (root / "tiles").mkdir()
    (root / "tiles/a.b3dm").write_bytes(b3dm(glb(to_gltf(enu["a"] - tA - rtcA), meshes["a"][1], "a"),
                                             {"BATCH_LENGTH": 0, "RTC_CENTER": rtcA.tolist()}))
    TA = np.eye(4)
    TA[:3, 3] = tA
    children.append({"boundingVolume": {"sphere": [*(enu["a"].mean(0) - tA), 20.0]}, "geometricError": 0,
                     "transform": col_major(TA), "content": {"uri": "tiles/a.b3dm"}})
    # b: GLB (3D Tiles 1.1 content) with CESIUM_RTC, no tile transform
    rtcB = enu["b"].mean(0).round(2)
    ext = {"CESIUM_RTC": {"center": rtcB.tolist()}}
    (root / "tiles/b.glb").write_bytes(glb(to_gltf(enu["b"] - rtcB), meshes["b"][1], "b", extensions=ext,
                                           required=("CESIUM_RTC",)))
    c, h = enu["b"].mean(0), np.ptp(enu["b"], axis=0) / 2 + 1
    children.append({"boundingVolume": {"box": [*c, h[0], 0, 0, 0, h[1], 0, 0, 0, h[2]]}, "geometricError": 0,
                     "content": {"uri": "tiles/b.glb"}})
    allv = np.vstack([meshes["a"][0], meshes["b"][0]]) + ORIGIN
    lon, lat = pyproj.Transformer.from_crs(CRS, "EPSG:4326", always_xy=True).transform(allv[:, 0], allv[:, 1])
    region = [np.radians(lon.min()) - 1e-6, np.radians(lat.min()) - 1e-6, np.radians(lon.max()) + 1e-6,
              np.radians(lat.max()) + 1e-6, allv[:, 2].min() - 1, allv[:, 2].max() + 1]
    write_json(root / "tileset.json", {
        "asset": {"version": "1.1"}, "geometricError": 100,
        "root": {"boundingVolume": {"region": region}, "geometricError": 100, "refine": "REPLACE",
                 "transform": col_major(R), "children": children}})
    return root, meshes


def test_tileset_reads_back_to_the_local_frame_within_a_millimetre(city_tileset):
    root, meshes = city_tileset
    scene = load_scene(root / "tileset.json", origin=ORIGIN, crs=CRS)
    assert scene.crs == CRS and [p.name for p in scene.parts] == ["tiles/a.b3dm/a", "tiles/b.glb/b"]
    errs = []
    for part, (v, f) in zip(scene.parts, meshes.values()):
        np.testing.assert_array_equal(part.faces, f)  # y-up -> z-up keeps the winding
        errs.append(np.abs(part.vertices.astype(np.float64) - v).max())
    print(f"tileset -> local: max vertex error {max(errs) * 1e3:.4f} mm")
    assert max(errs) < 1e-3
    # the same scene whatever origin is asked for (the shift happens in float64)
    other = load_scene(root / "tileset.json", origin=ORIGIN + [500.0, -300.0, 10.0], crs=CRS)
    d = other.parts[0].vertices.astype(np.float64) + [500.0, -300.0, 10.0] - meshes["a"][0]
    assert np.abs(d).max() < 1e-3


def test_tile_index_volumes_hold_their_content(city_tileset):
    root, meshes = city_tileset
    index = read_tile_index(root / "tileset.json")
    assert [(t.key, t.volume.kind) for t in index.tiles] == [("0", "region"), ("0.0", "sphere"), ("0.1", "box")]
    assert index.tiles[0].children == (1, 2) and index.tiles[1].parent == 0
    assert [t.key for t in index.select()] == ["0.0", "0.1"]
    assert index.tiles[0].geometric_error == 100 and index.tiles[1].geometric_error == 0
    for t, (v, _) in zip(index.tiles[1:], meshes.values()):
        e = local_to_ecef(v)
        assert all(t.volume.contains(p) for p in e)
        assert all(index.tiles[0].volume.contains(p) for p in e)  # the region's box
    # a point 10 m above the region's top is 10 m from it (its box is east-north-up)
    w, s, e, n, h0, h1 = index.tiles[0].volume.region
    top = geodetic_to_ecef(np.degrees((s + n) / 2), np.degrees((w + e) / 2), h1 + 10.0)
    assert index.tiles[0].volume.distance(top) == pytest.approx(10.0, abs=0.05)


def test_bounding_volume_distances():
    c = np.array([1.0, 2.0, 3.0])
    a = np.radians(30)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    box = BoundingVolume("box", c, rot * [2.0, 1.0, 0.5])
    assert box.contains(c + rot @ [1.9, -0.9, 0.4]) and not box.contains(c + rot @ [2.1, 0, 0])
    assert box.distance(c + rot @ [3.5, 0, 0]) == pytest.approx(1.5)
    assert box.distance(c + rot @ [5.0, 5.0, 0.5]) == pytest.approx(5.0)  # 3-4-5 off a corner edge
    flat = BoundingVolume("box", c, np.diag([2.0, 2.0, 0.0]))  # a flat tile still has an up axis
    assert flat.distance(c + [0.5, 0.5, 2.0]) == pytest.approx(2.0) and flat.contains(c + [1, 1, 0])
    sphere = BoundingVolume("sphere", c, np.eye(3) * 4, radius=4.0)
    assert sphere.distance(c + [0, 6, 0]) == pytest.approx(2.0) and sphere.contains(c + [0, 0, 3.9])


def test_ecef_to_wgs84_agrees_with_the_closed_form():
    rng = np.random.default_rng(1)
    lat, lon, h = rng.uniform(-89, 89, 500), rng.uniform(-180, 180, 500), rng.uniform(-500, 9000, 500)
    ecef = geodetic_to_ecef(lat, lon, h)
    g = GeoFrame().ecef_to_wgs84(ecef)
    north = np.radians(g.lat - lat) * A
    east = np.radians((g.lon - lon + 180) % 360 - 180) * A * np.cos(np.radians(lat))
    err = max(np.abs(north).max(), np.abs(east).max(), np.abs(g.alt - h).max())
    print(f"ECEF -> WGS84 vs closed form: {err * 1e3:.6f} mm")
    assert err < 1e-3
    assert np.abs(GeoFrame().wgs84_to_ecef(lat, lon, h) - ecef).max() < 1e-3
    frame = GeoFrame(CRS, ORIGIN)
    local = rng.uniform(-500, 500, (200, 3))
    np.testing.assert_allclose(frame.local_to_ecef(local), local_to_ecef(local), atol=1e-3)  # pyproj directly
    np.testing.assert_allclose(frame.ecef_to_local(frame.local_to_ecef(local)), local, atol=1e-6)


# ---------------------------------------------------------------------------- tree, LOD, Draco
def _box(size: float, offset=(0.0, 0.0, 0.0)):
    import trimesh

    m = trimesh.creation.box(extents=[size] * 3)
    return to_gltf(m.vertices + offset), m.faces


def test_external_tileset_transforms_and_lod_selection(tmp_path):
    import trimesh

    tetra = (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    (tmp_path / "coarse.glb").write_bytes(glb(to_gltf(tetra[0]), tetra[1], "coarse"))
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub/mid.glb").write_bytes(glb(*_box(2.0), "mid"))
    ico = trimesh.creation.icosphere(subdivisions=1)
    (tmp_path / "sub/leaf.b3dm").write_bytes(b3dm(glb(to_gltf(ico.vertices), ico.faces, "leaf")))
    vol = {"box": [0, 0, 0, 50, 0, 0, 0, 50, 0, 0, 0, 50]}
    T1, T2 = np.eye(4), np.eye(4)
    T1[:3, 3] = [100.0, 0, 0]
    T2[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    T2[:3, 3] = [0, 10.0, 0]
    write_json(tmp_path / "sub/tileset.json", {
        "asset": {"version": "1.0"}, "extensionsUsed": ["3DTILES_content_gltf"],
        "extensionsRequired": ["3DTILES_content_gltf"], "geometricError": 10,
        "root": {"boundingVolume": vol, "geometricError": 10, "refine": "ADD", "transform": col_major(T2),
                 "content": {"uri": "mid.glb"},
                 "children": [{"boundingVolume": vol, "geometricError": 0, "content": {"uri": "leaf.b3dm"}}]}})
    write_json(tmp_path / "tileset.json", {
        "asset": {"version": "1.0"}, "geometricError": 50,
        "root": {"boundingVolume": vol, "geometricError": 50, "refine": "REPLACE", "transform": col_major(T1),
                 "content": {"uri": "coarse.glb"}, "children": [
                     {"boundingVolume": vol, "geometricError": 10, "content": {"uri": "sub/tileset.json"}}]}})
    index = read_tile_index(tmp_path / "tileset.json")
    assert [t.key for t in index.tiles] == ["0", "0.0", "0.0.x0", "0.0.x0.0"]
    assert index.tiles[2].refine == "ADD" and index.tiles[2].source.name == "tileset.json"
    np.testing.assert_allclose(index.tiles[3].transform, T1 @ T2)
    assert [t.key for t in index.select()] == ["0.0.x0", "0.0.x0.0"]  # ADD keeps mid with the leaf
    assert [t.key for t in index.select(20.0)] == ["0.0.x0"]
    assert [t.key for t in index.select(60.0)] == ["0"]
    finest = load_scene(tmp_path / "tileset.json")
    assert [p.n_faces for p in finest.parts] == [12, 80] and finest.crs is None  # not earth-centred
    leaf = finest.parts[1].vertices.astype(np.float64)
    np.testing.assert_allclose(leaf, ico.vertices @ T2[:3, :3].T + [100.0, 10.0, 0.0], atol=1e-6)
    assert [p.n_faces for p in load_scene(tmp_path / "tileset.json", max_error=60.0).parts] == [4]


def test_draco_compressed_tiles(tmp_path, monkeypatch):
    v, f = house((10.0, 5.0, 1.0))
    ecef = local_to_ecef(v)
    centre = ecef.mean(0).round(1)
    T = np.eye(4)
    T[:3, 3] = centre  # no rotation: the tile frame is ECEF's own axes, z-up as 3D Tiles says
    (tmp_path / "d.glb").write_bytes(glb(to_gltf(ecef - centre), f, "d", draco=True))
    write_json(tmp_path / "tileset.json", {"asset": {"version": "1.1"}, "geometricError": 0, "root": {
        "boundingVolume": {"sphere": [0, 0, 0, 50]}, "geometricError": 0, "transform": col_major(T),
        "content": {"uri": "d.glb"}}})
    (p,) = load_scene(tmp_path / "tileset.json", origin=ORIGIN, crs=CRS).parts
    err = np.abs(p.vertices[p.faces].astype(np.float64) - v[f]).max()
    print(f"Draco (20 bits) tile -> local: {err * 1e3:.4f} mm")
    assert err < 1e-3
    monkeypatch.setitem(sys.modules, "DracoPy", None)  # as if it were not installed
    with pytest.raises(InputError, match=r"Draco-compressed; install DracoPy \(pip install 'meshloc\[draco\]'\)"):
        load_scene(tmp_path / "tileset.json", origin=ORIGIN, crs=CRS)


def test_b3dm_variants_cmpt_and_gltf_content(tmp_path):
    """RTC_CENTER in the feature table's binary body, Cesium's legacy b3dm header, a cmpt of
    both, and a .gltf tile with an external buffer (which must stay inside the folder)."""
    v, f = _box(2.0)
    rtc = np.array([10.0, 20.0, 30.0], np.float32)
    binary = b3dm(glb(v, f, "bin"), {"BATCH_LENGTH": 0, "RTC_CENTER": {"byteOffset": 0}}, rtc.tobytes())
    body = glb(v, f, "legacy")
    # legacy layout 1: magic, version, byteLength, batchLength, batchTableByteLength (20 bytes)
    bt = b'{"id":[]}'
    legacy = struct.pack("<4s4I", b"b3dm", 1, 20 + len(bt) + len(body), 0, len(bt)) + bt + body
    tiles = [binary + b"\0" * (-len(binary) % 8), legacy + b"\0" * (-len(legacy) % 8)]
    tiles[1] = tiles[1][:8] + struct.pack("<I", len(tiles[1])) + tiles[1][12:]
    cmpt = struct.pack("<4s3I", b"cmpt", 1, 16 + sum(map(len, tiles)), 2) + b"".join(tiles)
    (tmp_path / "c.cmpt").write_bytes(cmpt)
    # a .gltf whose positions live in an external .bin
    vb = np.ascontiguousarray(v, np.float32).tobytes()
    ib = np.ascontiguousarray(f, np.uint32).tobytes()
    (tmp_path / "g.bin").write_bytes(ib + vb)
    gl = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
          "nodes": [{"mesh": 0, "name": "g", "translation": [0, 0, -5.0]}],  # glTF -z: north once z-up
          "meshes": [{"primitives": [{"attributes": {"POSITION": 1}, "indices": 0}]}],
          "accessors": [{"bufferView": 0, "componentType": 5125, "count": f.size, "type": "SCALAR"},
                        {"bufferView": 1, "componentType": 5126, "count": len(v), "type": "VEC3",
                         "min": v.min(0).tolist(), "max": v.max(0).tolist()}],
          "bufferViews": [{"buffer": 0, "byteLength": len(ib)}, {"buffer": 0, "byteOffset": len(ib), "byteLength": len(vb)}],
          "buffers": [{"uri": "g.bin", "byteLength": len(ib) + len(vb)}]}
    write_json(tmp_path / "g.gltf", gl)
    vol = {"sphere": [0, 0, 0, 100]}
    write_json(tmp_path / "tileset.json", {"asset": {"version": "1.0"}, "geometricError": 1, "root": {
        "boundingVolume": vol, "geometricError": 1, "children": [
            {"boundingVolume": vol, "geometricError": 0, "content": {"uri": "c.cmpt"}},
            {"boundingVolume": vol, "geometricError": 0, "content": {"uri": "g.gltf"}}]}})
    scene = load_scene(tmp_path / "tileset.json")
    assert [p.name for p in scene.parts] == ["c.cmpt/bin", "c.cmpt/legacy", "g.gltf/g"]
    centres = [p.vertices.astype(np.float64).mean(0) for p in scene.parts]
    np.testing.assert_allclose(centres, [rtc, [0, 0, 0], [0, 5.0, 0]], atol=1e-5)
    gl["buffers"][0]["uri"] = "../g.bin"
    (tmp_path / "sub").mkdir()
    write_json(tmp_path / "sub/g.gltf", gl)
    write_json(tmp_path / "sub/tileset.json", {"asset": {"version": "1.1"}, "geometricError": 0, "root": {
        "boundingVolume": vol, "geometricError": 0, "content": {"uri": "g.gltf"}}})
    with pytest.raises(InputError, match=r"g.gltf: buffer '../g.bin' lies outside"):
        load_scene(tmp_path / "sub/tileset.json")


# ---------------------------------------------------------------------------- datasets and bad input
def _one_tile(folder: Path, uri: str = "t.glb", **root) -> Path:
    (folder / "t.glb").parent.mkdir(parents=True, exist_ok=True)
    (folder / "t.glb").write_bytes(glb(*_box(1.0), "t"))
    return write_json(folder / "tileset.json", {"asset": {"version": "1.1"}, "geometricError": 0, "root": {
        "boundingVolume": {"sphere": [0, 0, 0, 5]}, "geometricError": 0, "content": {"uri": uri}, **root}})


def _dataset(root: Path, mesh: list[str]) -> Path:
    write_json(root / "dataset.json", {"name": "t", "kind": "outdoor", "crs": CRS, "origin": ORIGIN.tolist(),
                                       "mesh": mesh})
    (root / "queries.txt").write_text("")
    return root


def test_dataset_names_a_tileset(tmp_path):
    from meshloc.datasets import Dataset

    ts = _one_tile(tmp_path / "ds/mesh/tiles")
    assert mesh_files(tmp_path / "ds/mesh") == [ts]  # a folder holding a tileset is the tileset
    _dataset(tmp_path / "ds", ["mesh/tiles/tileset.json"])
    assert load_dataset_scene(tmp_path / "ds").n_faces == 12
    assert Dataset.load(tmp_path / "ds").validate() == [f"{tmp_path / 'ds' / 'queries.txt'}: no queries"]
    (tmp_path / "ds/mesh/tiles/t.glb").unlink()
    problems = Dataset.load(tmp_path / "ds").validate()
    assert any("content 't.glb' not found" in p for p in problems), problems


def _expect(fn, *needles: str) -> str:
    with pytest.raises(InputError) as exc:
        fn()
    msg = str(exc.value)
    assert "\n" not in msg and all(n in msg for n in needles), msg
    return msg


def test_bad_tilesets_get_one_line_each(tmp_path):
    messages = {}
    ts = _one_tile(tmp_path / "missing", "gone/t.b3dm")
    messages["missing content"] = _expect(lambda: load_scene(ts), "tileset.json: tile 0: content 'gone/t.b3dm' not found")
    ts = _one_tile(tmp_path / "ext")
    js = json.loads(ts.read_text())
    js["extensionsRequired"] = ["3DTILES_future_thing"]
    write_json(ts, js)
    messages["tileset extension"] = _expect(lambda: load_scene(ts), "requires extension '3DTILES_future_thing'",
                                            "not supported")
    ts = _one_tile(tmp_path / "gext")
    (tmp_path / "gext/t.glb").write_bytes(glb(*_box(1.0), required=("EXT_meshopt_compression",)))
    messages["glTF extension"] = _expect(lambda: load_scene(ts), "t.glb: glTF requires extension "
                                                                 "'EXT_meshopt_compression'")
    # a tile outside the dataset folder (and the explicit way to allow it)
    _one_tile(tmp_path / "elsewhere")
    ds = tmp_path / "ds"
    _one_tile(ds / "mesh", "../../elsewhere/t.glb")
    _dataset(ds, ["mesh/tileset.json"])
    messages["outside the folder"] = _expect(lambda: load_dataset_scene(ds), "content '../../elsewhere/t.glb' lies "
                                                                             f"outside {ds.resolve()}", "allow_outside")
    assert load_scene(ds / "mesh/tileset.json", root=ds, allow_outside_paths=True).n_faces == 12
    # earth-centred tiles need a CRS
    T = np.eye(4)
    T[:3, 3] = local_to_ecef(np.zeros((1, 3)))[0]
    ts = _one_tile(tmp_path / "ecef", transform=col_major(T))
    messages["ECEF without CRS"] = _expect(lambda: load_scene(ts), "earth-centred (ECEF); a CRS is needed")
    assert load_scene(ts, crs=CRS).n_faces == 12
    ts = _one_tile(tmp_path / "pnts", "p.pnts")
    (tmp_path / "pnts/p.pnts").write_bytes(b"pnts" + b"\0" * 24)
    messages["point cloud"] = _expect(lambda: load_scene(ts), "p.pnts: tile content is a point cloud (pnts)")
    ts = _one_tile(tmp_path / "loop", "tileset.json")
    messages["cycle"] = _expect(lambda: load_scene(ts), "refers back to itself")
    ts = _one_tile(tmp_path / "implicit", implicitTiling={"subdivisionScheme": "QUADTREE"})
    messages["implicit tiling"] = _expect(lambda: load_scene(ts), "implicit tiling, which is not supported")
    for k, m in messages.items():
        print(f"{k}: {m}")


# ---------------------------------------------------------------------------- the synthetic city as 3D Tiles
SYNTH_ARGS = ["--seed", "2", "--size", "1", "--queries", "3", "--width", "128", "--texture-ppm", "4",
              "--map-texture-scale", "0.25"]


def synth(root: Path, fmt: str) -> Path:
    from typer.testing import CliRunner

    from meshloc.cli import app

    r = CliRunner().invoke(app, ["synth", "city", "--out", str(root / fmt), "--format", fmt, *SYNTH_ARGS])
    assert r.exit_code == 0, r.output
    return root / fmt


def compare_depths(a: Path, b: Path) -> float:
    """Max |depth difference| over a dataset's GT poses (embree), the hit masks being equal."""
    import renderers

    from meshloc.datasets import Dataset

    ds = Dataset.load(a)
    ra, rb = (renderers.create("embree", load_dataset_scene(p)) for p in (a, b))
    worst = 0.0
    for q in ds.queries:
        da, db = ra.render(q.camera, ds.gt[q.name]).depth, rb.render(q.camera, ds.gt[q.name]).depth
        hit = da > 0
        assert hit.mean() > 0.5 and np.array_equal(hit, db > 0), q.name
        worst = max(worst, float(np.abs(da - db)[hit].max()))
    return worst


def test_synth_city_as_3d_tiles_renders_like_the_glb(tmp_path):
    from typer.testing import CliRunner

    from meshloc.cli import app
    from meshloc.datasets import Dataset

    glb_ds, tiles_ds = synth(tmp_path, "glb"), synth(tmp_path, "3dtiles")
    ds = Dataset.load(tiles_ds)
    assert ds.info.mesh == ("mesh/tiles/tileset.json",) and ds.validate() == []
    index = read_tile_index(tiles_ds / "mesh/tiles/tileset.json")
    assert index.tiles[0].volume.kind == "region" and len(index.tiles) > 2
    assert abs(np.linalg.norm(index.tiles[0].transform[:3, 3]) - 6.36e6) < 3e4  # an ECEF root, near Berlin
    assert all(t.volume.kind == "box" and t.contents for t in index.tiles[1:])
    worst = compare_depths(glb_ds, tiles_ds)
    print(f"synth city: 3D Tiles vs GLB depth, max {worst * 1e3:.4f} mm")
    assert worst < 0.01
    # the same parameters in another format are not "the same folder"
    r = CliRunner().invoke(app, ["synth", "city", "--out", str(glb_ds), "--format", "3dtiles", *SYNTH_ARGS])
    assert r.exit_code == 2 and "holds the map as glb, not 3dtiles" in r.output
