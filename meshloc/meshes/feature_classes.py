"""Face labels from the feature ids of glTF content: where generic 3D Tiles and GLB files keep semantics.

Files from other tools (Cesium ion, photogrammetry and GIS exporters) keep a class per *feature*
(a building, a tree, a road), not per node name:

- 3D Tiles 1.0 b3dm: a ``_BATCHID`` vertex attribute indexes the tile's batch table (JSON
  arrays of ``BATCH_LENGTH`` values per property);
- 3D Tiles 1.1 / glTF: ``EXT_mesh_features`` gives a primitive ``_FEATURE_ID_n`` vertex attributes
  and the property table each indexes in ``EXT_structural_metadata`` (STRING or ENUM properties,
  in the GLB's binary chunk).

The class is the first property whose name is one of :data:`CLASS_PROPERTIES` (any case). Its
values map onto the fixed ids of :data:`TILE_LABELS` (the CityJSON vocabulary, plus vehicle and
person, at 100 and up so they never meet the indoor names of ``SEMANTIC_LABELS``), so every tile
of a tileset, streamed or not, agrees on the ids without a table gathered across tiles; a value
no word matches becomes "other". A face takes the feature of its first vertex (feature ids are
per object: a face's vertices agree), and ``nullFeatureId`` / out-of-range ids give "other" too.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.semantics import CLASS_NAMES
from meshloc.meshes.cityjson import CITYJSON_LABELS

CLASS_PROPERTIES = ("class", "classification", "semantic", "semantics", "label", "category", "type")
TILE_LABELS: dict[int, str] = {100 + k: v for k, v in CITYJSON_LABELS.items()} | {120: "vehicle", 121: "person"}
_IDS = {v: k for k, v in TILE_LABELS.items()}
OTHER = _IDS["other"]
# lower-case words (CamelCase split, e.g. "RoofSurface" -> "roof surface") -> a TILE_LABELS name
_WORDS: dict[str, str] = {
    **{w: "vegetation" for w in CLASS_NAMES["vegetation"]}, **{w: "water" for w in CLASS_NAMES["water"]},
    **{w: "vehicle" for w in ("car", "vehicle", "truck", "bus", "bicycle", "motorcycle")},
    **{w: "person" for w in ("person", "people", "pedestrian", "rider")},
    "roof": "roof", "wall": "wall", "facade": "wall", "ground": "ground", "terrain": "ground", "road": "road",
    "street": "road", "building": "building", "bridge": "bridge", "tunnel": "tunnel", "door": "door",
    "window": "window", "furniture": "furniture",
}
_COMPONENT = {"INT8": "<i1", "UINT8": "<u1", "INT16": "<i2", "UINT16": "<u2", "INT32": "<i4", "UINT32": "<u4",
              "INT64": "<i8", "UINT64": "<u8"}


def class_label(value: object) -> int:
    """The :data:`TILE_LABELS` id of a class value ("Tree", "RoofSurface", "high_vegetation"), else "other"."""
    words = re.sub(r"(?<=[a-z])(?=[A-Z])", " ", str(value)).lower().replace("-", " ").replace("_", " ").split()
    for w in words + [w.rstrip("s") for w in words]:
        if w in _WORDS:
            return _IDS[_WORDS[w]]
    return OTHER


def _class_key(props: dict) -> str | None:
    names = {k.lower(): k for k in props}
    return next((names[c] for c in CLASS_PROPERTIES if c in names), None)


def batch_table_classes(table: dict | None) -> list[int] | None:
    """Label per batch id from a b3dm batch table's JSON (None: no class property held as a JSON array)."""
    if not isinstance(table, dict):
        return None
    key = _class_key(table)
    values = table.get(key) if key else None
    return [class_label(v) for v in values] if isinstance(values, list) else None


def _view(js: dict, binary: bytes | None, i: int, path: Path) -> bytes:
    try:
        bv = js["bufferViews"][int(i)]
        start = int(bv.get("byteOffset", 0))
        return binary[start: start + int(bv["byteLength"])]
    except (KeyError, IndexError, TypeError, ValueError):
        raise InputError(path, f"EXT_structural_metadata: bad bufferView {i!r}") from None


def _table_classes(js: dict, binary: bytes | None, k: int, path: Path) -> list[int] | None:
    meta = (js.get("extensions") or {}).get("EXT_structural_metadata") or {}
    tables, schema = meta.get("propertyTables"), meta.get("schema")
    if not tables or not isinstance(schema, dict):  # no tables, or an external schema (schemaUri): not read
        return None
    try:
        table = tables[int(k)]
        schema_class = schema["classes"][table["class"]]
    except (KeyError, IndexError, TypeError, ValueError):
        raise InputError(path, f"EXT_mesh_features names property table {k!r}, which EXT_structural_metadata "
                               f"does not hold with a class of its schema") from None
    key = _class_key(table.get("properties") or {})
    if key is None or binary is None:  # tables in a .gltf's external buffers are not read (names label)
        return None
    try:
        prop, spec, n = table["properties"][key], (schema_class.get("properties") or {}).get(key) or {}, int(table["count"])
        kind = spec.get("type")
        if kind == "STRING":
            offsets = np.frombuffer(_view(js, binary, prop["stringOffsets"], path),
                                    _COMPONENT[prop.get("stringOffsetType", "UINT32")])
            raw = _view(js, binary, prop["values"], path)
            return [class_label(raw[offsets[j]: offsets[j + 1]].decode("utf-8", "replace")) for j in range(n)]
        if kind == "ENUM":
            enum = schema.get("enums", {}).get(spec.get("enumType"), {})
            names = {int(e["value"]): e["name"] for e in enum.get("values", [])}
            codes = np.frombuffer(_view(js, binary, prop["values"], path), _COMPONENT[enum.get("valueType", "UINT16")])
            return [class_label(names.get(int(c), "other")) for c in codes[:n]]
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise InputError(path, f"EXT_structural_metadata: property '{key}' of table {k!r} is malformed "
                               f"({type(e).__name__}: {e})") from None
    return None  # a numeric class code has no names to map


def metadata_classes(js: dict, binary: bytes | None, path: Path) -> dict[str, list[int]]:
    """Vertex attribute name ("_FEATURE_ID_0") -> label per feature id, from EXT_mesh_features feature
    ids that index an EXT_structural_metadata property table with a class property.

    trimesh does not say which glTF primitive a geometry came from, so an attribute index is taken
    to name the same property table in every primitive (the first one found): exporters write one."""
    out: dict[str, list[int]] = {}
    for mesh in js.get("meshes") or []:
        for prim in mesh.get("primitives") or []:
            for fid in ((prim.get("extensions") or {}).get("EXT_mesh_features") or {}).get("featureIds") or []:
                name = f"_FEATURE_ID_{fid.get('attribute')}"
                if "attribute" in fid and "propertyTable" in fid and name not in out:
                    labels = _table_classes(js, binary, fid["propertyTable"], path)
                    if labels is not None:
                        out[name] = labels
    return out


def face_labels(geom, classes: dict[str, list[int]]) -> np.ndarray | None:
    """(F,) int32 labels of a trimesh geometry from the first of its vertex attributes in ``classes``."""
    attrs = getattr(geom, "vertex_attributes", None) or {}
    for name, labels in classes.items():
        if name in attrs:
            ids = np.asarray(attrs[name]).reshape(len(geom.vertices), -1)[:, 0]
            first = np.rint(ids[np.asarray(geom.faces)[:, 0]]).astype(np.int64)
            table = np.asarray(list(labels) + [OTHER], np.int32)
            return table[np.where((first >= 0) & (first < len(labels)), first, len(labels))]
    return None
