"""Face labels from glTF feature ids (meshloc.meshes.feature_classes): a b3dm batch table and an
EXT_mesh_features + EXT_structural_metadata GLB, both written with pygltflib / by the 3D Tiles
spec, read back through load_scene with each feature's class on its faces."""

from __future__ import annotations

import json
import struct

import numpy as np
import pygltflib
import pytest

from meshloc.geometry.semantics import label_class
from meshloc.meshes.feature_classes import OTHER, TILE_LABELS, class_label
from meshloc.meshes.io import load_scene


def two_boxes():
    """Two unit boxes 10 m apart (feature 0 and feature 1): vertices, faces, per-vertex feature id."""
    import trimesh

    a, b = trimesh.creation.box(extents=[1, 1, 1]), trimesh.creation.box(extents=[1, 1, 1])
    v = np.r_[a.vertices, b.vertices + [10.0, 0, 0]]
    f = np.r_[a.faces, b.faces + len(a.vertices)]
    return v, f, np.r_[np.zeros(len(a.vertices)), np.ones(len(b.vertices))]


def glb_with_ids(attribute: str, prim_ext: dict | None = None, root_ext: dict | None = None,
                 tables: bytes = b"", table_views: list[tuple[int, int]] = ()) -> bytes:
    """A GLB through pygltflib whose primitive carries the feature id attribute ``attribute``;
    ``tables``: property-table bytes appended to the binary chunk, ``table_views`` their (offset, length)."""
    v, f, fid = two_boxes()
    ib, vb, fb = (np.ascontiguousarray(f, np.uint32).tobytes(), np.ascontiguousarray(v, np.float32).tobytes(),
                  np.ascontiguousarray(fid, np.float32).tobytes())
    pad = b"\0" * (-len(ib + vb + fb) % 8)
    blob = ib + vb + fb + pad
    views = [pygltflib.BufferView(buffer=0, byteOffset=0, byteLength=len(ib)),
             pygltflib.BufferView(buffer=0, byteOffset=len(ib), byteLength=len(vb)),
             pygltflib.BufferView(buffer=0, byteOffset=len(ib) + len(vb), byteLength=len(fb))]
    views += [pygltflib.BufferView(buffer=0, byteOffset=len(blob) + o, byteLength=n) for o, n in table_views]
    acc = [pygltflib.Accessor(bufferView=0, componentType=pygltflib.UNSIGNED_INT, count=f.size, type="SCALAR"),
           pygltflib.Accessor(bufferView=1, componentType=pygltflib.FLOAT, count=len(v), type="VEC3",
                              max=v.max(0).tolist(), min=v.min(0).tolist()),
           pygltflib.Accessor(bufferView=2, componentType=pygltflib.FLOAT, count=len(v), type="SCALAR")]
    attrs = pygltflib.Attributes(POSITION=1)
    setattr(attrs, attribute, 2)
    prim = pygltflib.Primitive(attributes=attrs, indices=0, extensions=prim_ext or {})
    used = ["EXT_mesh_features", "EXT_structural_metadata"] if root_ext else []
    g = pygltflib.GLTF2(scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(mesh=0, name="city")],
                        meshes=[pygltflib.Mesh(primitives=[prim], name="city")], accessors=acc, bufferViews=views,
                        buffers=[pygltflib.Buffer(byteLength=len(blob + tables))], extensionsUsed=used,
                        extensions=root_ext or {})
    g.set_binary_blob(blob + tables)
    return b"".join(g.save_to_bytes())


def b3dm(glb: bytes, batch_table: dict) -> bytes:
    """A b3dm by the 3D Tiles 1.0 spec: 28-byte header, feature table, batch table JSON, GLB (8-byte aligned)."""
    ftj = json.dumps({"BATCH_LENGTH": 2}).encode()
    ftj += b" " * (-(28 + len(ftj)) % 8)
    btj = json.dumps(batch_table).encode()
    btj += b" " * (-(28 + len(ftj) + len(btj)) % 8)
    body = ftj + btj + glb
    return struct.pack("<4s6I", b"b3dm", 1, 28 + len(body), len(ftj), 0, len(btj), 0) + body


def tileset(folder, uri: str):
    (folder / "tileset.json").write_text(json.dumps({"asset": {"version": "1.1"}, "geometricError": 0, "root": {
        "boundingVolume": {"sphere": [5, 0, 0, 20]}, "geometricError": 0, "content": {"uri": uri}}}))
    return folder / "tileset.json"


def labels_by_box(scene) -> tuple[str, str]:
    """The label name on the faces of the box at x ~ 0 and of the one at x ~ 10 (each must be one label)."""
    p = scene.parts[0]
    centre_x = p.vertices[p.faces].mean(1)[:, 0]
    out = []
    for sel in (centre_x < 5, centre_x > 5):
        ids = set(np.unique(p.face_labels[sel]).tolist())
        assert len(ids) == 1, ids
        out.append(scene.label_names[ids.pop()])
    return out[0], out[1]


def test_class_words_map_onto_fixed_ids():
    assert TILE_LABELS[class_label("Tree")] == "vegetation" == TILE_LABELS[class_label("high_vegetation")]
    assert TILE_LABELS[class_label("RoofSurface")] == "roof"
    assert TILE_LABELS[class_label("Cars")] == "vehicle" and label_class("vehicle") == "dynamic"
    assert class_label("lamp post") == OTHER and class_label(17) == OTHER
    assert min(TILE_LABELS) >= 100  # never an indoor SEMANTIC_LABELS id


def test_b3dm_batch_table_classes_label_the_faces(tmp_path):
    (tmp_path / "t.b3dm").write_bytes(b3dm(glb_with_ids("_BATCHID"), {"name": ["a", "b"], "Class": ["Tree", "RoofSurface"]}))
    scene = load_scene(tileset(tmp_path, "t.b3dm"))
    tree, roof = labels_by_box(scene)
    assert (tree, roof) == ("vegetation", "roof")
    assert label_class(tree) == "vegetation"  # so drop_classes=("vegetation",) drops it
    # without a class property the faces keep no label (the node name "city" holds no label word)
    (tmp_path / "t.b3dm").write_bytes(b3dm(glb_with_ids("_BATCHID"), {"name": ["a", "b"]}))
    assert load_scene(tmp_path / "tileset.json").parts[0].face_labels is None


def _string_table(values: list[str]) -> tuple[bytes, list[tuple[int, int]]]:
    data = "".join(values).encode()
    offsets = np.cumsum([0] + [len(s.encode()) for s in values]).astype(np.uint32).tobytes()
    data += b"\0" * (-len(data) % 8)
    return data + offsets, [(0, len("".join(values).encode())), (len(data), len(offsets))]


def structural_metadata(kind: str) -> tuple[dict, dict, bytes, list]:
    prim = {"EXT_mesh_features": {"featureIds": [{"featureCount": 2, "attribute": 0, "propertyTable": 0}]}}
    if kind == "STRING":
        blob, views = _string_table(["water", "Building"])
        prop = {"values": 3, "stringOffsets": 4}
        schema = {"classes": {"feature": {"properties": {"category": {"type": "STRING"}}}}}
    else:  # ENUM, UINT8 codes
        blob, views = np.array([7, 3], np.uint8).tobytes(), [(0, 2)]
        prop = {"values": 3}
        schema = {"enums": {"kinds": {"valueType": "UINT8", "values": [{"name": "Vegetation", "value": 3},
                                                                        {"name": "Bridge", "value": 7}]}},
                  "classes": {"feature": {"properties": {"category": {"type": "ENUM", "enumType": "kinds"}}}}}
    root = {"EXT_structural_metadata": {"schema": schema, "propertyTables": [
        {"class": "feature", "count": 2, "properties": {"category": prop}}]}}
    return prim, root, blob, views


@pytest.mark.parametrize("kind, expected", [("STRING", ("water", "building")), ("ENUM", ("bridge", "vegetation"))])
def test_ext_mesh_features_classes_label_the_faces(tmp_path, kind, expected):
    prim, root, blob, views = structural_metadata(kind)
    data = glb_with_ids("_FEATURE_ID_0", prim, root, blob, views)
    (tmp_path / "t.glb").write_bytes(data)
    assert labels_by_box(load_scene(tileset(tmp_path, "t.glb"))) == expected  # a 3D Tiles 1.1 tile
    (tmp_path / "plain.glb").write_bytes(data)
    assert labels_by_box(load_scene(tmp_path / "plain.glb")) == expected  # the same file as a plain GLB mesh


def test_a_missing_property_table_is_one_line(tmp_path):
    prim, root, blob, views = structural_metadata("STRING")
    prim["EXT_mesh_features"]["featureIds"][0]["propertyTable"] = 3
    (tmp_path / "t.glb").write_bytes(glb_with_ids("_FEATURE_ID_0", prim, root, blob, views))
    from meshloc.errors import InputError

    with pytest.raises(InputError, match=r"t.glb: EXT_mesh_features names property table 3"):
        load_scene(tmp_path / "t.glb")


def test_malformed_class_tables_are_one_line_and_external_schemas_are_skipped(tmp_path):
    from meshloc.errors import InputError

    prim, root, blob, views = structural_metadata("STRING")
    del root["EXT_structural_metadata"]["propertyTables"][0]["properties"]["category"]["stringOffsets"]
    (tmp_path / "t.glb").write_bytes(glb_with_ids("_FEATURE_ID_0", prim, root, blob, views))
    with pytest.raises(InputError, match=r"t.glb: EXT_structural_metadata: property 'category' of table 0 is malformed"):
        load_scene(tmp_path / "t.glb")
    prim, root, blob, views = structural_metadata("STRING")
    root["EXT_structural_metadata"] = {"schemaUri": "schema.json", **{k: v for k, v in root["EXT_structural_metadata"]
                                                                      .items() if k != "schema"}}
    (tmp_path / "t.glb").write_bytes(glb_with_ids("_FEATURE_ID_0", prim, root, blob, views))
    assert load_scene(tmp_path / "t.glb").parts[0].face_labels is None  # an external schema is not read: no labels
    bad = b3dm(glb_with_ids("_BATCHID"), {"class": ["a", "b"]}).replace(b'{"class"', b'{"class"'[:-1] + b"!")
    (tmp_path / "b.b3dm").write_bytes(bad)
    with pytest.raises(InputError, match=r"b.b3dm: b3dm: batch table is not valid JSON"):
        load_scene(tileset(tmp_path, "b.b3dm"))
