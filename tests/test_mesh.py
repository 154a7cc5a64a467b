"""Mesh loading/saving: formats written here with trimesh (or by hand) and read back by meshloc."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image
from trimesh.visual import ColorVisuals, TextureVisuals
from trimesh.visual.material import PBRMaterial, SimpleMaterial

from meshloc.errors import InputError
from meshloc.meshes.io import load_dataset_scene, load_scene, save_scene
from meshloc.geometry.scene import MeshPart, MeshScene

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ODM = SHARED / "odm-toufeng"


def _corners(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3, 3) face-corner positions: independent of how a loader numbers vertices."""
    return np.asarray(vertices, np.float64)[np.asarray(faces)]


def _rng_image(rng, h=12, w=20) -> np.ndarray:
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _write_double_ply(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    """A binary PLY with float64 coordinates (trimesh's exporter would write float32)."""
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
              "property double x\nproperty double y\nproperty double z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    rec = np.zeros(len(f), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    rec["n"], rec["v"] = 3, f
    path.write_bytes(header.encode() + np.asarray(v, "<f8").tobytes() + rec.tobytes())


# ---------------------------------------------------------------------------- formats
def test_ply_vertex_colours(tmp_path):
    rng = np.random.default_rng(0)
    m = trimesh.creation.icosphere(subdivisions=1)
    cols = rng.integers(0, 256, (len(m.vertices), 4), dtype=np.uint8)
    m.visual = ColorVisuals(m, vertex_colors=cols)
    m.export(tmp_path / "c.ply")
    scene = load_scene(tmp_path / "c.ply")
    (p,) = scene.parts
    assert p.vertices.dtype == np.float32 and p.faces.dtype == np.int32
    np.testing.assert_array_equal(p.faces, m.faces)
    np.testing.assert_allclose(p.vertices, m.vertices, atol=1e-6)
    np.testing.assert_array_equal(p.colors, cols[:, :3])
    assert p.texture is None and p.face_labels is None and scene.crs is None
    np.testing.assert_array_equal(scene.origin, 0.0)


@pytest.mark.parametrize("prop", ["label", "semantic"])
def test_ply_face_labels(tmp_path, prop):
    m = trimesh.creation.box()
    labels = np.array([0, 0, 1, 1, 2, 2, 3, 3, 4, 5, -1, 2], np.int32)
    m.face_attributes[prop] = labels
    m.export(tmp_path / "l.ply")
    scene = load_scene(tmp_path / "l.ply")
    np.testing.assert_array_equal(scene.face_labels, labels)
    assert scene.has_labels


def test_ply_quads_with_labels_are_triangulated_with_their_label(tmp_path):
    # a 2x1 strip of quads plus one triangle, ASCII, labels per polygon
    text = "\n".join([
        "ply", "format ascii 1.0", "element vertex 7",
        "property float x", "property float y", "property float z",
        "element face 3", "property list uchar int vertex_indices", "property int label", "end_header",
        "0 0 0", "1 0 0", "2 0 0", "0 1 0", "1 1 0", "2 1 0", "3 0 0",
        "4 0 1 4 3 2", "3 1 6 2 5", "4 1 2 5 4 4", ""])
    (tmp_path / "q.ply").write_text(text)
    scene = load_scene(tmp_path / "q.ply")
    polys = {2: {0, 1, 4, 3}, 5: {1, 6, 2}, 4: {1, 2, 5, 4}}
    (p,) = scene.parts
    assert p.n_faces == 5
    for tri, lab in zip(p.faces, p.face_labels):
        assert set(tri.tolist()) <= polys[int(lab)]


def _write_polygon_ply(path: Path, sizes: list[int], binary: bool) -> dict[int, set[int]]:
    """A PLY of polygons with ``sizes`` corners, each on vertices of its own and with a label of
    its own (7 * index - 1); returns {label: its vertex ids}."""
    rng = np.random.default_rng(len(sizes))
    starts = np.cumsum([0] + sizes[:-1])
    polys = [list(range(s, s + n)) for s, n in zip(starts, sizes)]
    labels = [7 * i - 1 for i in range(len(sizes))]
    v = rng.normal(size=(sum(sizes), 3))
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0", f"element vertex {len(v)}",
            "property float x", "property float y", "property float z", f"element face {len(polys)}",
            "property list uchar int vertex_indices", "property int label", "end_header"]
    if binary:
        faces = b"".join(np.uint8(len(p)).tobytes() + np.asarray(p + [lab], "<i4").tobytes()
                         for p, lab in zip(polys, labels))
        path.write_bytes(("\n".join(head) + "\n").encode() + v.astype("<f4").tobytes() + faces)
    else:
        rows = [" ".join(map(str, r)) for r in v] + [f"{len(p)} {' '.join(map(str, p))} {lab}"
                                                    for p, lab in zip(polys, labels)]
        path.write_text("\n".join(head + rows) + "\n")
    return {lab: set(p) for p, lab in zip(polys, labels)}


@pytest.mark.parametrize("sizes,binary", [
    ([4, 3, 5, 4, 6, 3, 5, 4, 8, 3], False),  # interleaved: trimesh reorders triangles, quads, fans
    ([4, 4, 4, 4], True), ([5, 5, 5], True), ([5, 5, 5], False), ([3, 3, 3], True)])  # binary lists: one size
def test_ply_polygon_labels_land_on_their_triangles(tmp_path, sizes, binary):
    polys = _write_polygon_ply(tmp_path / "p.ply", sizes, binary)
    (p,) = load_scene(tmp_path / "p.ply").parts
    assert p.n_faces == sum(n - 2 for n in sizes)
    for tri, lab in zip(p.faces, p.face_labels):
        assert set(tri.tolist()) <= polys[int(lab)]  # polygons share no vertex: the triangle is that one's
    counts = dict(zip(*np.unique(p.face_labels, return_counts=True)))
    assert counts == {lab: len(vs) - 2 for lab, vs in polys.items()}


def test_obj_mtl_texture(tmp_path):
    rng = np.random.default_rng(1)
    img = _rng_image(rng)
    m = trimesh.creation.box()
    uv = rng.random((len(m.vertices), 2))
    m.visual = TextureVisuals(uv=uv, material=SimpleMaterial(image=Image.fromarray(img)))
    m.export(tmp_path / "t.obj")
    assert any(p.suffix == ".mtl" for p in tmp_path.iterdir())
    (p,) = load_scene(tmp_path / "t.obj").parts
    np.testing.assert_array_equal(p.texture, img)
    assert p.colors is None
    # same faces with the same corners and corner UVs (OBJ loaders may renumber vertices)
    np.testing.assert_allclose(_corners(p.vertices, p.faces), _corners(m.vertices, m.faces), atol=1e-6)
    np.testing.assert_allclose(p.uv[p.faces], uv[m.faces], atol=1e-6)


def test_obj_map_kd_with_options_still_loads_its_texture(tmp_path):
    rng = np.random.default_rng(2)
    img = _rng_image(rng, 8, 8)
    Image.fromarray(img).save(tmp_path / "my tex.png")
    (tmp_path / "a.mtl").write_text("newmtl m0\nKd 1 1 1\nmap_Kd -s 1 1 1 -bm 0.5 my tex.png\n")
    (tmp_path / "a.obj").write_text("mtllib a.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                    "usemtl m0\nf 1/1 2/2 3/3\n")
    (p,) = load_scene(tmp_path / "a.obj").parts
    np.testing.assert_array_equal(p.texture, img)
    np.testing.assert_allclose(p.uv[p.faces[0]], [[0, 0], [1, 0], [0, 1]], atol=1e-7)


def _two_primitive_glb(path: Path, rng) -> dict:
    imgs = [_rng_image(rng, 8, 16), _rng_image(rng, 16, 8)]
    a, b = trimesh.creation.box(), trimesh.creation.icosphere(subdivisions=1)
    uva, uvb = rng.random((len(a.vertices), 2)), rng.random((len(b.vertices), 2))
    a.visual = TextureVisuals(uv=uva, material=PBRMaterial(baseColorTexture=Image.fromarray(imgs[0])))
    b.visual = TextureVisuals(uv=uvb, material=PBRMaterial(baseColorTexture=Image.fromarray(imgs[1])))
    Ta = trimesh.transformations.rotation_matrix(np.radians(30), [0, 0, 1])
    Ta[:3, 3] = [10.0, -4.0, 2.5]
    s = trimesh.Scene()
    s.add_geometry(a, node_name="wall_north", geom_name="meshA", transform=Ta)
    s.add_geometry(b, node_name="tree", geom_name="Floor_mesh")
    path.write_bytes(s.export(file_type="glb"))
    return {"wall_north": (a, uva, imgs[0], Ta), "tree": (b, uvb, imgs[1], np.eye(4))}


def test_glb_primitives_become_parts_with_transforms_textures_and_name_labels(tmp_path):
    truth = _two_primitive_glb(tmp_path / "s.glb", np.random.default_rng(3))
    scene = load_scene(tmp_path / "s.glb")
    assert len(scene.parts) == 2
    for p in scene.parts:
        key = p.name.split("/")[-1]
        mesh, uv, img, T = truth[key]
        v_world = mesh.vertices @ T[:3, :3].T + T[:3, 3]
        np.testing.assert_allclose(_corners(p.vertices, p.faces), _corners(v_world, mesh.faces), atol=1e-5)
        np.testing.assert_allclose(p.uv[p.faces], uv[mesh.faces], atol=1e-6)
        np.testing.assert_array_equal(p.texture, img)
    labels = {p.name.split("/")[-1]: set(p.face_labels.tolist()) for p in scene.parts}
    assert labels == {"wall_north": {2}, "tree": {0}}  # node name first, else the mesh name
    assert scene.parts[1].face_offset == scene.parts[0].n_faces


@pytest.mark.parametrize("name,label", [
    ("Wall_01", 2), ("SM_floor", 0), ("WallNorth", 2), ("roomCeiling", 1), ("doors", 3), ("Opening.002", 5),
    ("WINDOW", 4), ("wallpaper", None), ("indoor", None), ("floorplan", None), ("Object_3", None)])
def test_labels_from_names(name, label):
    from meshloc.meshes.gltf import label_from_names, unlabelled_name

    assert label_from_names(name) == label
    assert label_from_names(unlabelled_name(name)) is None  # what save_scene writes for label -1


def test_folder_of_tiles(tmp_path):
    tiles = tmp_path / "tiles"
    (tiles / "b").mkdir(parents=True)
    boxes = []
    for i, rel in enumerate(["a0.ply", "b/b1.obj", "c2.glb"]):
        m = trimesh.creation.box(extents=[1, 1, 1 + i])
        m.apply_translation([3.0 * i, 0, 0])
        m.export(tiles / rel)
        boxes.append(m)
    (tiles / "notes.txt").write_text("not a mesh")
    scene = load_scene(tiles)
    assert [Path(s).name for s in scene.source] == ["a0.ply", "b1.obj", "c2.glb"]  # sorted paths
    assert len(scene.parts) == 3 and scene.n_faces == 36
    lo, hi = scene.bounds
    np.testing.assert_allclose(lo, [-0.5, -0.5, -1.5], atol=1e-6)
    np.testing.assert_allclose(hi, [6.5, 0.5, 1.5], atol=1e-6)
    got = sorted(p.vertices[:, 0].mean() for p in scene.parts)
    np.testing.assert_allclose(got, [0.0, 3.0, 6.0], atol=1e-6)


# ---------------------------------------------------------------------------- precision
def test_crs_coordinates_are_shifted_in_float64(tmp_path):
    rng = np.random.default_rng(4)
    origin = np.array([1_000_000.0, 2_700_000.0, 0.0])
    v64 = origin + np.column_stack([rng.uniform(-300, 300, 200), rng.uniform(-300, 300, 200), rng.uniform(50, 120, 200)])
    faces = rng.integers(0, 200, (150, 3))
    _write_double_ply(tmp_path / "big.ply", v64, faces)
    truth = v64 - origin

    scene = load_scene(tmp_path / "big.ply", origin=origin)  # auto-detected: |x| > 1e5
    err = np.abs(scene.parts[0].vertices.astype(np.float64) - truth).max()
    naive = np.abs(v64.astype(np.float32).astype(np.float64) - origin - truth).max()
    assert err < 1e-4  # float32 rounding of offsets < 300 m: ~1.5e-5 m
    assert naive > 0.02  # float32 spacing at 2.7e6 m is 0.25 m
    np.testing.assert_array_equal(scene.origin, origin)

    # no origin: a round one is chosen, heights stay absolute, the geometry is the same
    auto = load_scene(tmp_path / "big.ply")
    assert auto.origin[2] == 0.0 and np.all(auto.origin % 100 == 0)
    back = auto.parts[0].vertices.astype(np.float64) + auto.origin
    assert np.abs(back - v64).max() < 1e-4


def test_glb_node_translation_at_crs_scale(tmp_path):
    # georeferenced GLBs often keep small vertices and a huge node translation
    m = trimesh.creation.box(extents=[2.0, 3.0, 4.0])
    s = trimesh.Scene()
    T = np.eye(4)
    T[:3, 3] = [652_123.456, 6_862_987.654, 35.0]
    s.add_geometry(m, node_name="tile", transform=T)
    (tmp_path / "g.glb").write_bytes(s.export(file_type="glb"))
    origin = np.array([652_000.0, 6_863_000.0, 0.0])
    (p,) = load_scene(tmp_path / "g.glb", origin=origin).parts
    expect = m.vertices.astype(np.float32).astype(np.float64) + T[:3, 3] - origin
    np.testing.assert_allclose(_corners(p.vertices, p.faces), _corners(expect, m.faces), atol=1e-4)


def test_shift_from_crs_forces_the_shift(tmp_path):
    m = trimesh.creation.box()
    m.export(tmp_path / "b.ply")
    o = np.array([0.25, 0.5, 0.0])
    plain = load_scene(tmp_path / "b.ply", origin=o)
    shifted = load_scene(tmp_path / "b.ply", origin=o, shift_from_crs=True)
    np.testing.assert_allclose(plain.parts[0].vertices, m.vertices, atol=1e-7)
    np.testing.assert_allclose(shifted.parts[0].vertices, m.vertices - o, atol=1e-7)


# ---------------------------------------------------------------------------- saving
def _appearance(s: MeshScene) -> dict:
    """{face corners: (label, per-corner colour or uv)}: compares scenes whatever their
    part order, vertex numbering or colour representation (face vs vertex colours)."""
    out = {}
    for p in s.parts:
        c = _corners(p.vertices, p.faces).round(5)
        labs = p.face_labels if p.face_labels is not None else np.full(p.n_faces, -1)
        if p.face_colors is not None:
            look = np.repeat(p.face_colors[:, None], 3, axis=1).astype(np.float64)
        elif p.colors is not None:
            look = p.colors[p.faces].astype(np.float64)
        else:
            look = p.uv[p.faces].astype(np.float64).round(5)
        for i in range(p.n_faces):
            out[c[i].tobytes()] = (int(labs[i]), look[i].tobytes())
    return out


def _labelled_scene(rng) -> MeshScene:
    a, b = trimesh.creation.box(), trimesh.creation.icosphere(subdivisions=1)
    b.apply_translation([5.0, 0.0, 0.0])
    pa = MeshPart("room", a.vertices, a.faces, colors=rng.integers(0, 256, (len(a.vertices), 3), dtype=np.uint8),
                  face_labels=rng.integers(-1, 6, len(a.faces)))
    pb = MeshPart("thing", b.vertices, b.faces, face_colors=rng.integers(0, 256, (len(b.faces), 3), dtype=np.uint8))
    return MeshScene([pa, pb], origin=[292500.0, 2730800.0, 12.5], crs="EPSG:32651")


def test_ply_round_trip_keeps_labels_colours_origin_and_crs(tmp_path):
    scene = _labelled_scene(np.random.default_rng(5))
    save_scene(scene, tmp_path / "out.ply")
    back = load_scene(tmp_path / "out.ply")
    (p,) = back.parts
    assert _appearance(back) == _appearance(scene)  # geometry, labels and colours, face by face
    np.testing.assert_array_equal(back.face_labels, scene.face_labels)  # and in the same order
    np.testing.assert_array_equal(back.origin, scene.origin)
    assert back.crs == "EPSG:32651"
    # the file's own origin is re-based onto a requested one, in float64
    shift = np.array([100.0, -50.0, 0.0])
    other = load_scene(tmp_path / "out.ply", origin=scene.origin + shift)
    np.testing.assert_array_equal(other.origin, scene.origin + shift)
    np.testing.assert_allclose(other.parts[0].vertices, p.vertices - shift, atol=1e-5)
    # a scene of vertex colours only keeps its vertex numbering exactly
    single = MeshScene([scene.parts[0]], origin=scene.origin, crs=scene.crs)
    save_scene(single, tmp_path / "one.ply")
    (q,) = load_scene(tmp_path / "one.ply").parts
    np.testing.assert_array_equal(q.vertices, scene.parts[0].vertices)
    np.testing.assert_array_equal(q.faces, scene.parts[0].faces)
    np.testing.assert_array_equal(q.colors, scene.parts[0].colors)


def test_ply_round_trip_textured(tmp_path):
    rng = np.random.default_rng(6)
    m = trimesh.creation.box()
    part = MeshPart("t", m.vertices, m.faces, uv=rng.random((len(m.vertices), 2)), texture=_rng_image(rng))
    save_scene(MeshScene([part]), tmp_path / "tex.ply")
    assert (tmp_path / "tex_texture.png").is_file()
    (p,) = load_scene(tmp_path / "tex.ply").parts
    np.testing.assert_array_equal(p.texture, part.texture)
    np.testing.assert_array_equal(p.uv, part.uv)
    np.testing.assert_array_equal(p.vertices, part.vertices)
    # two textured parts cannot share one PLY
    with pytest.raises(InputError, match="two.ply: PLY holds one texture"):
        save_scene(MeshScene([part, MeshPart("u", m.vertices, m.faces, uv=part.uv, texture=part.texture)]),
                   tmp_path / "two.ply")


def test_glb_round_trip(tmp_path):
    rng = np.random.default_rng(7)
    scene = _labelled_scene(rng)
    m = trimesh.creation.box()
    scene = MeshScene(scene.parts + [MeshPart("tex", m.vertices + 9.0, m.faces, uv=rng.random((8, 2)),
                                              texture=_rng_image(rng))], origin=scene.origin, crs=scene.crs)
    save_scene(scene, tmp_path / "out.glb")
    back = load_scene(tmp_path / "out.glb")
    np.testing.assert_array_equal(back.origin, scene.origin)
    assert back.crs == scene.crs and back.n_faces == scene.n_faces

    assert _appearance(back) == _appearance(scene)
    tex = [p for p in back.parts if p.texture is not None]
    assert len(tex) == 1
    np.testing.assert_array_equal(tex[0].texture, scene.parts[2].texture)


# ---------------------------------------------------------------------------- errors
def _ok_box(path: Path) -> None:
    trimesh.creation.box().export(path)


def _expect_error(path_arg, needle: str, *more: str):
    with pytest.raises(InputError) as exc:
        load_scene(path_arg)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg, msg
    for m in more:
        assert m in msg, msg
    return msg


def test_missing_file(tmp_path):
    _expect_error(tmp_path / "nope.ply", "nope.ply", "not found")


def test_unknown_extension(tmp_path):
    trimesh.creation.box().export(tmp_path / "x.stl")
    _expect_error(tmp_path / "x.stl", "x.stl", "unknown mesh format")


def test_empty_mesh(tmp_path):
    pc = trimesh.PointCloud(np.random.default_rng(0).random((10, 3)))
    pc.export(tmp_path / "points.ply")
    _expect_error(tmp_path / "points.ply", "points.ply", "no faces")
    (tmp_path / "empty.obj").write_text("# nothing\nv 0 0 0\n")
    _expect_error(tmp_path / "empty.obj", "empty.obj")


def test_corrupt_files(tmp_path):
    (tmp_path / "bad.glb").write_bytes(b"glTF" + bytes(range(100)))
    _expect_error(tmp_path / "bad.glb", "bad.glb", "cannot read GLB")
    (tmp_path / "bad.ply").write_bytes(b"hello world" * 10)
    _expect_error(tmp_path / "bad.ply", "bad.ply", "not a PLY")
    _ok_box(tmp_path / "full.ply")
    data = (tmp_path / "full.ply").read_bytes()
    (tmp_path / "cut.ply").write_bytes(data[: len(data) - 20])
    _expect_error(tmp_path / "cut.ply", "cut.ply", "cannot read PLY")


def _textured_obj(tmp_path: Path) -> Path:
    m = trimesh.creation.box()
    m.visual = TextureVisuals(uv=np.random.default_rng(0).random((8, 2)),
                              material=SimpleMaterial(image=Image.fromarray(np.zeros((4, 4, 3), np.uint8))))
    m.export(tmp_path / "t.obj")
    return tmp_path / "t.obj"


def test_obj_texture_missing_or_corrupt(tmp_path):
    obj = _textured_obj(tmp_path)
    mtl = next(tmp_path.glob("*.mtl"))
    png = next(tmp_path.glob("*.png"))
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 20)
    _expect_error(obj, mtl.name, png.name, "not a readable image")
    png.unlink()
    _expect_error(obj, mtl.name, png.name, "not found")
    mtl.unlink()
    _expect_error(obj, obj.name, mtl.name, "not found")


def test_truncated_texture_is_reported(tmp_path):
    obj = _textured_obj(tmp_path)
    png = next(tmp_path.glob("*.png"))
    big = np.random.default_rng(1).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    Image.fromarray(big).save(tmp_path / "big.jpg", quality=90)
    data = (tmp_path / "big.jpg").read_bytes()
    png.unlink()
    mtl = next(tmp_path.glob("*.mtl"))
    mtl.write_text(mtl.read_text().replace(png.name, "cut.jpg"))
    (tmp_path / "cut.jpg").write_bytes(data[: len(data) // 2])
    _expect_error(obj, "cut.jpg", "cannot be decoded")


def test_ply_texture_file_missing(tmp_path):
    rng = np.random.default_rng(8)
    m = trimesh.creation.box()
    save_scene(MeshScene([MeshPart("t", m.vertices, m.faces, uv=rng.random((8, 2)), texture=_rng_image(rng))]),
               tmp_path / "tex.ply")
    (tmp_path / "tex_texture.png").unlink()
    _expect_error(tmp_path / "tex.ply", "tex.ply", "tex_texture.png", "not found")


def test_gltf_with_missing_image(tmp_path):
    _two_primitive_glb(tmp_path / "s.glb", np.random.default_rng(9))
    s = trimesh.load_scene(tmp_path / "s.glb")
    files = s.export(file_type="gltf")  # {name: bytes}: the .gltf JSON plus buffers and images
    for name, blob in files.items():
        (tmp_path / name).write_bytes(blob)
    gltf = tmp_path / "model.gltf"
    js = json.loads(gltf.read_bytes())
    js["images"] = [{"uri": "missing.png"}] + js.get("images", [])[1:]
    gltf.write_text(json.dumps(js))
    _expect_error(gltf, "model.gltf", "missing.png", "not found")


def test_folder_without_meshes(tmp_path):
    (tmp_path / "readme.txt").write_text("x")
    _expect_error(tmp_path, tmp_path.name, "no mesh files")


# ---------------------------------------------------------------------------- datasets
def test_load_dataset_scene(tmp_path):
    (tmp_path / "mesh").mkdir()
    m = trimesh.creation.box()
    m.export(tmp_path / "mesh" / "m.ply")
    d = {"name": "t", "kind": "outdoor", "crs": "EPSG:32651", "origin": [292500.0, 2730800.0, 0.0],
         "mesh": ["mesh/m.ply"]}
    (tmp_path / "dataset.json").write_text(json.dumps(d))
    scene = load_dataset_scene(tmp_path)
    assert scene.crs == "EPSG:32651"
    np.testing.assert_array_equal(scene.origin, d["origin"])
    np.testing.assert_allclose(scene.parts[0].vertices, m.vertices, atol=1e-7)  # stored local: not shifted
    d.pop("mesh")
    (tmp_path / "dataset.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="dataset.json: 'mesh'"):
        load_dataset_scene(tmp_path)
    with pytest.raises(InputError, match="dataset.json: file not found"):
        load_dataset_scene(tmp_path / "mesh")


@pytest.mark.shared
@pytest.mark.skipif(not (ODM / "dataset.json").is_file(), reason="needs ../shared/data/odm-toufeng")
def test_odm_toufeng_textured_mesh():
    scene = load_dataset_scene(ODM)
    assert scene.crs == "EPSG:32651"
    np.testing.assert_array_equal(scene.origin, [292500.0, 2730800.0, 0.0])
    (p,) = scene.parts
    assert scene.n_faces == 389_950 and len(p.vertices) == 195_844  # as its README states
    assert p.texture is not None and p.texture.shape == (1776, 1948, 3)  # 1948 x 1776 texels
    # its header: "UV = normalised x,y over the vertex bbox"; OpenGL v grows with northing
    lo, hi = p.vertices.min(0), p.vertices.max(0)
    np.testing.assert_allclose(p.uv, (p.vertices[:, :2] - lo[:2]) / (hi[:2] - lo[:2]), atol=1e-4)
    assert 57 < lo[2] < hi[2] < 113.5  # DSM heights 57-113 m, local z == CRS z (origin z 0)
