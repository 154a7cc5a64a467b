"""CityJSON in and out: a hand-written model with known semantic surfaces (an L-shaped building
with a window in a hole of its wall, a TIN relief, an instanced tree) read in three versions,
checked against analytic areas and cjio's decompression, and rendered with the right labels."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

import renderers
from meshloc.errors import InputError
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.meshes.cityjson import CITYJSON_LABELS, read_cityjson
from meshloc.meshes.io import load_dataset_scene, load_scene

CRS = "EPSG:32633"
ORIGIN = np.array([391000.0, 5820000.0, 34.0])
TRANSLATE = [391000.0, 5820000.0, 30.0]
FOOT = np.array([[0, 0], [12, 0], [12, 5], [5, 5], [5, 10], [0, 10]], float) + 20.0  # L, counter-clockwise
H = 8.0
WINDOW = (24.0, 27.0, 2.0, 5.0)  # x0, x1, z0, z1 on the south wall (y = 20)
AREAS = {"roof": 85.0, "ground": 85.0, "wall": 44 * H - 9.0, "window": 9.0}


class Model:
    """Vertices in local coordinates; the writer turns them into CRS coordinates."""

    def __init__(self) -> None:
        self.v: list[list[float]] = []

    def add(self, *pts) -> list[int]:
        out = []
        for p in pts:
            self.v.append([float(x) for x in p])
            out.append(len(self.v) - 1)
        return out


def import_cjio():
    """cjio's cityjson module, without the global change it makes on import: it replaces the
    json module's float encoder (floats written with 6 decimals, the C encoder turned off),
    which would silently change every JSON file and hash written later in this process."""
    import json.encoder as enc

    saved_c, had_float = enc.c_make_encoder, "float" in vars(enc)
    try:
        from cjio import cityjson
    finally:
        enc.c_make_encoder = saved_c
        if not had_float:
            vars(enc).pop("float", None)  # the encoder's `float` is the builtin again
    return cityjson


def model_json(version: str = "2.0") -> dict:
    m = Model()
    base = m.add(*[(x, y, 0.0) for x, y in FOOT])
    top = m.add(*[(x, y, H) for x, y in FOOT])
    n = len(FOOT)
    x0, x1, z0, z1 = WINDOW
    hole = m.add((x0, 20, z0), (x0, 20, z1), (x1, 20, z1), (x1, 20, z0))  # clockwise seen from the south
    win = [hole[0], hole[3], hole[2], hole[1]]
    surfaces = [[base[::-1]]]  # ground, facing down
    values = [0]
    for k in range(n):
        ring = [base[k], base[(k + 1) % n], top[(k + 1) % n], top[k]]
        surfaces.append([ring, hole] if k == 0 else [ring])
        values.append(1)
    surfaces += [[top], [win]]
    values += [2, 3]
    box = m.add((20, 20, 0), (32, 20, 0), (32, 30, 0), (20, 30, 0), (20, 20, H), (32, 20, H), (32, 30, H), (20, 30, H))
    lod1 = [[[box[i] for i in f]] for f in ([0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7])]
    tin = m.add((-40, -10, 0), (0, -10, 0), (0, 60, 0), (-40, 60, 0))
    tree_ref = m.add((-10, 40, 0))
    lod2 = "2.2" if version != "1.0" else 2
    objects = {
        "bldg": {"type": "Building", "geometry": [
            {"type": "MultiSurface", "lod": "1" if version != "1.0" else 1, "boundaries": lod1},
            {"type": "Solid", "lod": lod2, "boundaries": [surfaces], "semantics": {
                "surfaces": [{"type": "GroundSurface"}, {"type": "WallSurface"}, {"type": "RoofSurface"},
                             {"type": "Window"}], "values": [values]}}]},
        "dtm": {"type": "TINRelief", "geometry": [{"type": "CompositeSurface", "lod": lod2,
                                                   "boundaries": [[[tin[0], tin[1], tin[2]]], [[tin[0], tin[2], tin[3]]]]}]},
        "tree": {"type": "SolitaryVegetationObject", "geometry": [{
            "type": "GeometryInstance", "template": 0, "boundaries": [tree_ref[0]],
            "transformationMatrix": [1.5, 0, 0, 0, 0, 1.5, 0, 0, 0, 0, 1.5, 0, 0, 0, 0, 1]}]},
    }
    pyramid = [[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [0, 0, 4]]
    templates = {"templates": [{"type": "MultiSurface", "lod": lod2, "boundaries": [
        [[0, 1, 4]], [[1, 2, 4]], [[2, 3, 4]], [[3, 0, 4]], [[3, 2, 1, 0]]]}], "vertices-templates": pyramid}
    crs_v = np.asarray(m.v) + ORIGIN
    doc = {"type": "CityJSON", "version": version, "CityObjects": objects, "geometry-templates": templates}
    if version == "1.0":  # no transform; the URN form of the CRS; numeric LoDs
        doc["metadata"] = {"referenceSystem": "urn:ogc:def:crs:EPSG::32633"}
        doc["vertices"] = crs_v.tolist()
    else:
        doc["metadata"] = {"referenceSystem": "https://www.opengis.net/def/crs/EPSG/0/32633"}
        doc["transform"] = {"scale": [0.001] * 3, "translate": TRANSLATE}
        doc["vertices"] = np.rint((crs_v - TRANSLATE) / 0.001).astype(int).tolist()
    return doc


def write(path: Path, doc: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def areas_by_label(part) -> dict[int, float]:
    v = part.vertices.astype(np.float64)[part.faces]
    a = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    return {int(lab): float(a[part.face_labels == lab].sum()) for lab in np.unique(part.face_labels)}


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return write(tmp_path_factory.mktemp("cj") / "model.city.json", model_json("2.0"))


# ---------------------------------------------------------------------------- geometry
def test_surfaces_areas_and_winding(model):
    scene = load_scene(model, origin=ORIGIN)
    assert scene.crs == "EPSG:32633" and [p.name for p in scene.parts] == [
        "model/Building", "model/SolitaryVegetationObject", "model/TINRelief"]
    assert {scene.label_names[k] for k in (0, 1, 2, 3, 9)} == {"ground", "roof", "wall", "vegetation", "window"}
    bldg, tree, tin = scene.parts
    got = areas_by_label(bldg)
    names = {CITYJSON_LABELS[k]: a for k, a in got.items()}
    assert names == pytest.approx(AREAS, abs=1e-3)  # the hole is cut out of the wall, the L roof is not convex
    # faces keep their ring's orientation: the roof faces up, the ground down, the window south
    v = bldg.vertices.astype(np.float64)[bldg.faces]
    nz = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert np.all(nz[bldg.face_labels == 1, 2] > 0) and np.all(nz[bldg.face_labels == 0, 2] < 0)
    assert np.all(nz[bldg.face_labels == 9, 1] < 0)
    assert areas_by_label(tin) == {0: pytest.approx(40 * 70)}
    # the instanced pyramid: scaled by 1.5 around its reference point
    tv = tree.vertices.astype(np.float64)
    np.testing.assert_allclose(tv.min(0), [-11.5, 38.5, 0], atol=1e-6)
    np.testing.assert_allclose(tv.max(0), [-8.5, 41.5, 6], atol=1e-6)
    assert set(tree.face_labels) == {3}


def test_vertices_and_areas_agree_with_cjio(model):
    """cjio decompresses the vertices and triangulates (holes through Shewchuk's Triangle) on its own."""
    cj = import_cjio()

    with open(model) as f:
        cm = cj.CityJSON(file=f)
    assert cm.get_epsg() == 32633
    groups, ref = [], []
    for ln in cm.export2obj(sloppy=False).getvalue().splitlines():
        tok = ln.split()
        if tok and tok[0] == "v":
            ref.append([float(x) for x in tok[1:4]])
        elif tok and tok[0] == "o":
            groups.append((tok[1], []))
        elif tok and tok[0] == "f":
            groups[-1][1].append([int(x) - 1 for x in tok[1:4]])
    ref = np.asarray(ref)
    raw = read_cityjson(model)
    ours = np.concatenate([p.vertices for p in raw.parts if "Vegetation" not in p.name])  # CRS, float64
    d = np.abs(ours[:, None, :] - ref[None]).max(-1).min(1)  # every vertex (not instanced) is one of cjio's
    print(f"CityJSON vertices vs cjio: {d.max() * 1e3:.4f} mm")
    assert d.max() < 1e-3 and raw.crs == "EPSG:32633"

    def area(v, f):
        t = np.asarray(v, np.float64)[np.asarray(f)]
        return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()

    cj_areas = [(name, area(ref, f)) for name, f in groups if f]
    assert [n for n, _ in cj_areas] == ["bldg", "bldg", "dtm"]  # LoD 1 and 2.2; cjio skips the instanced tree
    by_name = {p.name.split("/")[1]: area(p.vertices, p.faces) for p in raw.parts}
    print(f"areas: building {by_name['Building']:.4f} (cjio {cj_areas[1][1]:.4f}) m2")
    assert by_name["Building"] == pytest.approx(cj_areas[1][1], abs=1e-3)
    assert by_name["TINRelief"] == pytest.approx(cj_areas[2][1], abs=1e-3)


def test_versions_and_levels_of_detail(tmp_path, model):
    ref = read_cityjson(model)
    for version in ("1.0", "1.1"):
        raw = read_cityjson(write(tmp_path / f"v{version}.city.json", model_json(version)))
        assert raw.crs == "EPSG:32633" and [p.name.split("/")[1] for p in raw.parts] == [
            p.name.split("/")[1] for p in ref.parts]
        for a, b in zip(raw.parts, ref.parts):
            np.testing.assert_allclose(a.vertices[a.faces], b.vertices[b.faces], atol=1e-6)
            np.testing.assert_array_equal(a.face_labels, b.face_labels)
    lod1 = read_cityjson(model, lod="1")
    assert [p.name for p in lod1.parts] == ["model/Building"]  # the other objects have no LoD 1
    assert len(lod1.parts[0].faces) == 10
    assert set(lod1.parts[0].face_labels) == {15}  # no semantics: labelled by the object type


# ---------------------------------------------------------------------------- labels in renders
def test_semantic_surfaces_render_with_their_labels(model):
    scene = load_scene(model, origin=ORIGIN)
    r = renderers.create("embree", scene)
    cam = Camera.from_fov(64, 48, 40.0)
    ids = {v: k for k, v in CITYJSON_LABELS.items()}
    views = {  # eye, target, up -> the label at the centre pixel, and its z-depth
        "roof": ((22.5, 22.5, 40.0), (22.5, 22.5, 0.0), (0, 1, 0), 32.0),
        "window": ((25.5, 5.0, 3.5), (25.5, 20.0, 3.5), (0, 0, 1), 15.0),
        "ground": ((23.0, 22.0, -10.0), (23.0, 22.0, 0.0), (0, 1, 0), 10.0),  # the building's floor, from below
        "vegetation": ((-10.0, 30.0, 1.0), (-10.0, 40.0, 1.0), (0, 0, 1), 10.0 - 1.5 * 5 / 6),  # the pyramid's face
        "wall": ((30.0, 5.0, 6.5), (30.0, 20.0, 6.5), (0, 0, 1), 15.0),
    }
    for name, (eye, target, up, depth) in views.items():
        res = r.render(cam, Pose.look_at(eye, target, up))
        assert res.label[24, 32] == ids[name], (name, res.label[24, 32])
        assert res.depth[24, 32] == pytest.approx(depth, abs=0.02), name
    res = r.render(cam, Pose.look_at(*views["window"][:3]))
    assert {ids["window"], ids["wall"]} <= set(np.unique(res.label))  # the window sits in its wall


# ---------------------------------------------------------------------------- datasets and bad input
def test_dataset_names_a_cityjson_file(tmp_path):
    doc = model_json("2.0")
    write(tmp_path / "ds/mesh/model.json", doc)  # a plain .json, recognised by its content
    (tmp_path / "ds/queries.txt").write_text("")
    info = {"name": "c", "kind": "outdoor", "crs": "EPSG:32633", "origin": ORIGIN.tolist(), "mesh": ["mesh/model.json"]}
    write(tmp_path / "ds/dataset.json", info)
    scene = load_dataset_scene(tmp_path / "ds")
    # building: ground 4 + holed wall 8 + walls 5 x 2 + roof 4 + window 2; relief 2; tree 4 + base 2
    assert scene.crs == "EPSG:32633" and scene.n_faces == 28 + 2 + 6
    # a compound CRS (ETRS89 / UTM 33N + DHHN92 height) matches its projected part; another CRS does not
    doc["metadata"]["referenceSystem"] = "https://www.opengis.net/def/crs/EPSG/0/5556"
    write(tmp_path / "ds/mesh/model.json", doc)
    info["crs"] = "EPSG:25833"
    write(tmp_path / "ds/dataset.json", info)
    assert load_dataset_scene(tmp_path / "ds").crs == "EPSG:25833"
    info["crs"] = "EPSG:32632"
    write(tmp_path / "ds/dataset.json", info)
    with pytest.raises(InputError, match="declares CRS 'EPSG:5556' but 'EPSG:32632' was requested"):
        load_dataset_scene(tmp_path / "ds")


def test_bad_cityjson_gets_one_line_each(tmp_path):
    def expect(doc, *needles):
        p = write(tmp_path / "bad.city.json", doc)
        with pytest.raises(InputError) as exc:
            load_scene(p)
        msg = str(exc.value)
        assert "\n" not in msg and all(n in msg for n in needles), msg
        print(msg)

    doc = model_json()
    del doc["metadata"]["referenceSystem"]
    expect(doc, "bad.city.json: no CRS: metadata.referenceSystem is missing")
    doc = model_json()
    doc["CityObjects"]["dtm"]["geometry"][0]["boundaries"][0][0][1] = 10_000
    expect(doc, "city object 'dtm': vertex index outside the")
    doc = model_json()
    doc["version"] = "3.0"
    expect(doc, "CityJSON version '3.0' is not read")
    doc = model_json()
    doc["CityObjects"]["bldg"]["geometry"][1]["semantics"]["values"][0][2] = 7
    expect(doc, "city object 'bldg': semantics value 7 names no surface")
    doc = model_json()
    doc["CityObjects"]["tree"]["geometry"][0]["template"] = 3
    expect(doc, "GeometryInstance names template 3, but the file has 1")
    expect({"type": "FeatureCollection"}, "not a CityJSON file")
    doc = copy.deepcopy(model_json())
    doc["metadata"]["referenceSystem"] = "https://www.opengis.net/def/crs/NOPE/0/1"
    expect(doc, "is not a CRS pyproj knows")


# ---------------------------------------------------------------------------- the synthetic city as CityJSON
def test_synth_city_as_cityjson_renders_like_the_glb_with_the_city_labels(tmp_path):
    cj = import_cjio()

    from meshloc.datasets import Dataset
    from meshloc.geometry.scene import MeshPart, MeshScene
    from meshloc.synth import CITY_LABELS, CityParams, build_city
    from test_tiles3d import SYNTH_ARGS, compare_depths, synth  # tests/ is on sys.path (rootdir-less test files)

    glb_ds, cj_ds = synth(tmp_path, "glb"), synth(tmp_path, "cityjson")
    ds = Dataset.load(cj_ds)
    assert ds.info.mesh == ("mesh/city.city.json",) and ds.validate() == []
    with open(cj_ds / "mesh/city.city.json") as f:
        cm = cj.CityJSON(file=f)
    assert cm.get_epsg() == 32633 and "transform" in cm.j  # compressed vertices, the city's CRS
    types = {o["type"] for o in cm.j["CityObjects"].values()}
    assert types == {"Building", "TINRelief", "SolitaryVegetationObject", "CityFurniture"}
    worst = compare_depths(glb_ds, cj_ds)
    print(f"synth city: CityJSON vs GLB depth, max {worst * 1e3:.4f} mm")
    assert worst < 0.01
    # labels: the query scene's labels on the map's geometry, rendered, against the CityJSON's
    args = dict(zip(SYNTH_ARGS[::2], SYNTH_ARGS[1::2]))
    city = build_city(CityParams(seed=int(args["--seed"]), size=int(args["--size"]), n_queries=3, image_width=128,
                                 texture_ppm=4.0, ground_ppm=round(4.0 * 7 / 12, 4), map_texture_scale=0.25))
    labels = {p.name: p.face_labels for p in city.query_scene.parts}
    truth = MeshScene([MeshPart(p.name, p.vertices, p.faces, face_labels=labels[p.name]) for p in city.map_scene.parts],
                      origin=city.map_scene.origin, crs=city.map_scene.crs)
    r_truth, r_cj = renderers.create("embree", truth), renderers.create("embree", load_dataset_scene(cj_ds))
    seen = set()
    for q in ds.queries:
        a, b = r_truth.render(q.camera, ds.gt[q.name]).label, r_cj.render(q.camera, ds.gt[q.name]).label
        assert (a == b).mean() > 0.995, q.name
        seen |= set(np.unique(b[b >= 0]).tolist())
    assert seen >= {0, 2} and seen <= {0, 1, 2, 3, 4}
    assert {CITYJSON_LABELS[k] for k in (0, 1, 3, 4)} == {"ground", "roof", "vegetation", "furniture"}
    assert [CITY_LABELS[k] for k in (0, 1, 2, 3, 4)] == ["ground", "roof", "facade", "tree", "pole"]


def test_cjio_leaves_json_encoding_alone():
    import json
    import pathlib

    import_cjio()
    assert json.dumps({"b": [1, 2.5, None], "x": pathlib.Path("/a")}, default=str) == '{"b": [1, 2.5, null], "x": "/a"}'
