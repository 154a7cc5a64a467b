"""CityJSON 1.0 / 1.1 / 2.0 in and out: city objects triangulated, semantic surfaces as labels.

>>> raw = read_cityjson("city.city.json")            # CRS coordinates (float64), labels, the CRS
>>> save_cityjson(scene, "out.city.json", object_type=lambda part: "Building")

Reading takes the format directly (plain JSON; cjio is a command-line tool around a dict
and triangulates on its own): vertices are decompressed with ``transform`` (``v * scale +
translate``, float64), every geometry of the finest LoD of each object (or of ``lod``) is
walked (MultiSurface, CompositeSurface, Solid, MultiSolid, CompositeSolid and
GeometryInstance of a template; points and lines are skipped), and each polygon (outer
ring + holes) is projected on its plane (Newell normal) and triangulated by earcut
(mapbox-earcut), keeping the ring's orientation. Parts are one per object type.

The CRS is ``metadata.referenceSystem`` (an OGC URL or URN, or 0.9's ``crs.epsg``), as
``EPSG:code``; a file without one is refused. Appearance (textures, materials) is not read.

Labels (:data:`CITYJSON_LABELS`): a semantic surface type gives the label, else the object
type does. The ids agree with the synthetic city (:data:`meshloc.synth.city.CITY_LABELS`:
0 ground, 1 roof, 2 facade/wall, 3 tree, 4 pole, 7 detail), so a synthetic city written as
CityJSON reads back with its own labels, and with the indoor table
(:data:`~meshloc.geometry.scene.SEMANTIC_LABELS`) on 0 (floor / ground) and 2 (wall);
openings and the other classes take ids 8 and up (the indoor door = 3 / window = 4 would
collide with the city's tree and pole).
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.meshes.raw import RawFile, RawPart, one_line
from meshloc.util.files import write_text_atomic

VERSIONS = ("1.0", "1.1", "2.0")
CITYJSON_LABELS: dict[int, str] = {
    0: "ground", 1: "roof", 2: "wall", 3: "vegetation", 4: "furniture", 7: "installation", 8: "door",
    9: "window", 10: "closure", 11: "outer_ceiling", 12: "outer_floor", 13: "road", 14: "water",
    15: "building", 16: "bridge", 17: "tunnel", 18: "other", 19: "interior",
}
SURFACE_LABELS: dict[str, int] = {
    "GroundSurface": 0, "RoofSurface": 1, "WallSurface": 2, "Door": 8, "Window": 9, "ClosureSurface": 10,
    "OuterCeilingSurface": 11, "OuterFloorSurface": 12, "TrafficArea": 13, "AuxiliaryTrafficArea": 13,
    "TransportationMarking": 13, "TransportationHole": 13, "WaterSurface": 14, "WaterGroundSurface": 14,
    "WaterClosureSurface": 10, "InteriorWallSurface": 19, "CeilingSurface": 19, "FloorSurface": 19,
}
OBJECT_LABELS: dict[str, int] = {
    "TINRelief": 0, "LandUse": 0, "SolitaryVegetationObject": 3, "PlantCover": 3, "CityFurniture": 4,
    "BuildingInstallation": 7, "BuildingConstructiveElement": 7, "BridgeInstallation": 7,
    "BridgeConstructiveElement": 7, "TunnelInstallation": 7, "Road": 13, "Railway": 13, "TransportSquare": 13,
    "Waterway": 13, "WaterBody": 14,
}
OBJECT_PREFIXES = (("Building", 15), ("Bridge", 16), ("Tunnel", 17))  # parts, rooms, storeys, furniture
OTHER = 18
# the surface type each label is written as (the inverse of SURFACE_LABELS for building surfaces)
LABEL_SURFACES = {0: "GroundSurface", 1: "RoofSurface", 2: "WallSurface", 8: "Door", 9: "Window",
                  10: "ClosureSurface", 11: "OuterCeilingSurface", 12: "OuterFloorSurface"}
_CRS_RE = re.compile(r"EPSG(?:/\d+/|::|:)(\d+)\s*$", re.IGNORECASE)
_DEPTH = {"MultiSurface": 1, "CompositeSurface": 1, "Solid": 2, "MultiSolid": 3, "CompositeSolid": 3}


def looks_like_cityjson(head: bytes) -> bool:
    return re.search(rb'"type"\s*:\s*"CityJSON"', head) is not None


def object_label(kind: str) -> int:
    if kind in OBJECT_LABELS:
        return OBJECT_LABELS[kind]
    return next((lab for prefix, lab in OBJECT_PREFIXES if kind.startswith(prefix)), OTHER)


# ---------------------------------------------------------------------------- reading
def read_cityjson(path: str | Path, lod: str | None = None) -> RawFile:
    """A CityJSON file as parts in CRS coordinates (float64), one per object type, with labels."""
    path = Path(path)
    try:
        js = json.loads(path.read_bytes())
    except OSError as e:
        raise InputError(path, f"cannot read: {one_line(e)}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"not valid JSON: {one_line(e)}") from None
    if not isinstance(js, dict) or js.get("type") != "CityJSON":
        raise InputError(path, "not a CityJSON file (its 'type' must be \"CityJSON\")")
    version = str(js.get("version", ""))
    if version not in VERSIONS:
        raise InputError(path, f"CityJSON version {version!r} is not read (versions {', '.join(VERSIONS)})")
    crs = read_crs(js, path)
    V = _vertices(js.get("vertices"), path, "vertices")
    tr = js.get("transform")
    if tr is not None:
        try:
            scale = np.asarray(tr["scale"], np.float64).reshape(3)
            translate = np.asarray(tr["translate"], np.float64).reshape(3)
        except (KeyError, TypeError, ValueError):
            raise InputError(path, "'transform' needs 3 numbers in 'scale' and 3 in 'translate'") from None
        V = V * scale + translate
    reader = _Reader(path, V, js.get("geometry-templates"))
    objects = js.get("CityObjects")
    if not isinstance(objects, dict):
        raise InputError(path, "'CityObjects' must be an object")
    for oid, obj in objects.items():
        if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
            raise InputError(path, f"city object {oid!r} has no 'type'")
        geoms = obj.get("geometry") or []
        chosen = [g for g in geoms if isinstance(g, dict) and _lod(reader.resolved(g, oid)) is not None]
        if lod is not None:
            chosen = [g for g in chosen if _lod(reader.resolved(g, oid)) == float(lod)]
        elif chosen:
            best = max(_lod(reader.resolved(g, oid)) for g in chosen)
            chosen = [g for g in chosen if _lod(reader.resolved(g, oid)) == best]
        for g in chosen:
            reader.geometry(g, oid, obj["type"])
    parts = reader.parts(path.name.split(".")[0])
    if not parts:
        raise InputError(path, "CityJSON file has no surfaces" + (f" at LoD {lod}" if lod is not None else ""))
    return RawFile(path, parts, crs=crs, in_crs=True, label_names=dict(CITYJSON_LABELS))


def read_crs(js: dict, path: Path) -> str:
    """``metadata.referenceSystem`` as ``EPSG:code`` (or as written, when pyproj reads it)."""
    meta = js.get("metadata") if isinstance(js.get("metadata"), dict) else {}
    ref = meta.get("referenceSystem")
    if ref is None and isinstance(meta.get("crs"), dict) and "epsg" in meta["crs"]:  # CityJSON 0.9
        ref = f"EPSG:{meta['crs']['epsg']}"
    if not isinstance(ref, str) or not ref.strip():
        raise InputError(path, "no CRS: metadata.referenceSystem is missing (CityJSON coordinates must name "
                               "their CRS, e.g. \"https://www.opengis.net/def/crs/EPSG/0/7415\")")
    m = _CRS_RE.search(ref.strip())
    if m:
        return f"EPSG:{int(m.group(1))}"
    import pyproj
    from pyproj.exceptions import CRSError

    try:
        pyproj.CRS.from_user_input(ref)
    except CRSError:
        raise InputError(path, f"metadata.referenceSystem {ref[:80]!r} is not a CRS pyproj knows") from None
    return ref


def _vertices(v, path: Path, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        raise InputError(path, f"'{what}' must be a list of [x, y, z]") from None
    if a.size == 0:
        return np.zeros((0, 3))
    if a.ndim != 2 or a.shape[1] != 3 or not np.all(np.isfinite(a)):
        raise InputError(path, f"'{what}' must be a list of [x, y, z] with finite numbers")
    return a


def _lod(g) -> float | None:
    """A geometry's LoD as a number (1.0 wrote numbers, 1.1+ strings like "2.2"); None for points/lines."""
    if g is None or g.get("type") not in _DEPTH:
        return None
    try:
        return float(g.get("lod", 0))
    except (TypeError, ValueError):
        return 0.0


class _Reader:
    """Collects triangles per object type over the file's vertices (and instanced templates')."""

    def __init__(self, path: Path, V: np.ndarray, templates) -> None:
        self.path, self.V = path, V
        self.extra: list[np.ndarray] = []  # instanced template vertices, appended after V
        self.n_extra = 0
        self.faces: dict[str, list[np.ndarray]] = defaultdict(list)
        self.labels: dict[str, list[np.ndarray]] = defaultdict(list)
        self.templates = (templates or {}).get("templates") or [] if isinstance(templates, dict) else []
        tv = (templates or {}).get("vertices-templates") if isinstance(templates, dict) else None
        self.template_vertices = _vertices(tv or [], path, "vertices-templates")

    def resolved(self, g: dict, oid: str) -> dict | None:
        if g.get("type") != "GeometryInstance":
            return g
        k = g.get("template")
        if not isinstance(k, int) or not 0 <= k < len(self.templates):
            raise InputError(self.path, f"city object {oid!r}: GeometryInstance names template {k!r}, "
                                        f"but the file has {len(self.templates)}")
        return self.templates[k]

    def geometry(self, g: dict, oid: str, kind: str) -> None:
        where = f"city object {oid!r}"
        if g.get("type") == "GeometryInstance":
            t = self.resolved(g, oid)
            try:
                M = np.asarray(g.get("transformationMatrix", np.eye(4).ravel()), np.float64).reshape(4, 4)
                ref = self.V[int(g["boundaries"][0])]
            except (KeyError, IndexError, TypeError, ValueError):
                raise InputError(self.path, f"{where}: GeometryInstance needs a reference vertex and a "
                                            "16-number transformationMatrix") from None
            tv = self.template_vertices @ M[:3, :3].T + M[:3, 3] + ref
            offset = len(self.V) + self.n_extra
            self.extra.append(tv)
            self.n_extra += len(tv)
            return self._surfaces(t, where, kind, self.template_vertices.shape[0], offset)
        self._surfaces(g, where, kind, len(self.V), 0)

    def _surfaces(self, g: dict, where: str, kind: str, n_vertices: int, offset: int) -> None:
        sem = g.get("semantics") if isinstance(g.get("semantics"), dict) else None
        surface_labels = [SURFACE_LABELS.get(s.get("type"), OTHER) if isinstance(s, dict) else OTHER
                          for s in (sem or {}).get("surfaces") or []]
        default = object_label(kind)
        depth = _DEPTH[g["type"]]
        V = self.V if offset == 0 else self.extra[-1]
        for rings, value in _walk(g.get("boundaries"), (sem or {}).get("values"), depth, self.path, where):
            try:
                rings = [np.asarray(r, np.int64).reshape(-1) for r in rings]
            except (TypeError, ValueError):
                raise InputError(self.path, f"{where}: a ring must be a list of vertex indices") from None
            if any(r.size and (r.min() < 0 or r.max() >= n_vertices) for r in rings):
                raise InputError(self.path, f"{where}: vertex index outside the {n_vertices} vertices")
            tri = triangulate(V, rings)
            if len(tri) == 0:
                continue
            if value is None:
                label = default
            elif isinstance(value, int) and 0 <= value < len(surface_labels):
                label = surface_labels[value]
            else:
                raise InputError(self.path, f"{where}: semantics value {value!r} names no surface")
            self.faces[kind].append(tri + offset)
            self.labels[kind].append(np.full(len(tri), label, np.int32))

    def parts(self, stem: str) -> list[RawPart]:
        allv = np.concatenate([self.V] + self.extra) if self.extra else self.V
        out = []
        for kind in sorted(self.faces):
            faces = np.concatenate(self.faces[kind])
            used, inv = np.unique(faces, return_inverse=True)
            out.append(RawPart(name=f"{stem}/{kind}", vertices=allv[used], faces=inv.reshape(-1, 3).astype(np.int32),
                               face_labels=np.concatenate(self.labels[kind])))
        return out


def _walk(b, values, depth: int, path: Path, where: str) -> Iterator[tuple[list, object]]:
    """(rings of one surface, its semantics value) for boundaries nested ``depth`` lists above surfaces."""
    if not isinstance(b, list):
        raise InputError(path, f"{where}: boundaries must be nested lists")
    if values is not None and (not isinstance(values, list) or len(values) != len(b)):
        raise InputError(path, f"{where}: semantics values do not match the boundaries")
    for k, item in enumerate(b):
        v = None if values is None else values[k]
        if depth == 1:
            if not isinstance(item, list) or not item:
                raise InputError(path, f"{where}: a surface must be a list of rings")
            yield item, v
        else:
            yield from _walk(item, v, depth - 1, path, where)


def triangulate(V: np.ndarray, rings: list[np.ndarray]) -> np.ndarray:
    """Triangles (T, 3) of vertex indices for a planar polygon (outer ring, then holes), facing
    the way the outer ring turns; empty for a degenerate polygon."""
    rings = [r[:-1] if len(r) > 1 and r[0] == r[-1] else r for r in rings]  # a repeated closing vertex
    outer = rings[0]
    if len(outer) < 3:
        return np.zeros((0, 3), np.int64)
    if len(outer) == 3 and len(rings) == 1:
        return outer.reshape(1, 3)
    idx = np.concatenate(rings)
    p = V[idx]
    q = V[outer] - V[outer].mean(0)
    n = np.cross(q, np.roll(q, -1, axis=0)).sum(0)  # Newell's normal of the outer ring
    ln = np.linalg.norm(n)
    if ln == 0:
        return np.zeros((0, 3), np.int64)
    n /= ln
    u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    rel = p - p[0]
    xy = np.column_stack([rel @ u, rel @ w])
    import mapbox_earcut

    ends = np.cumsum([len(r) for r in rings]).astype(np.uint32)
    tri = np.asarray(mapbox_earcut.triangulate_float64(xy, ends), np.int64).reshape(-1, 3)
    if len(tri) == 0:
        return np.zeros((0, 3), np.int64)
    a, b, c = (p[tri[:, k]] for k in range(3))
    flip = np.cross(b - a, c - a) @ n < 0
    tri[flip] = tri[flip][:, ::-1]
    return idx[tri]


# ---------------------------------------------------------------------------- writing
def save_cityjson(scene: MeshScene, path: str | Path, object_type: Callable[[MeshPart], str | None],
                  scale: float = 0.001, lod: str = "2", title: str | None = None) -> None:
    """Write a scene as CityJSON 2.0: one city object per part (``object_type(part)``; None skips
    it), every triangle a surface, vertices in the scene's CRS compressed by ``transform``
    (``scale`` metres; shared where they quantize to the same point). Building surfaces
    carry semantics from ``face_labels`` (:data:`LABEL_SURFACES`); other objects are
    labelled by their type when read back."""
    import pyproj

    path = Path(path)
    if scene.crs is None:
        raise InputError(path, "CityJSON needs a CRS, and the scene has none")
    epsg = pyproj.CRS.from_user_input(scene.crs).to_epsg()
    if epsg is None:
        raise InputError(path, f"CRS {scene.crs!r} has no EPSG code to write as metadata.referenceSystem")
    chosen = [(p, object_type(p)) for p in scene.parts]
    chosen = [(p, k) for p, k in chosen if k is not None]
    if not chosen:
        raise InputError(path, "no part of the scene is written (object_type gave None for all)")
    crs_v = [p.vertices.astype(np.float64) + scene.origin for p, _ in chosen]
    allv = np.concatenate(crs_v)
    translate = np.floor(allv.min(0))  # whole metres: exact in JSON and in float64
    q = np.rint((allv - translate) / scale).astype(np.int64)
    uniq, inv = np.unique(q, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    objects, start, names = {}, 0, set()
    for (part, kind), v in zip(chosen, crs_v):
        f = inv[start: start + len(v)][part.faces]
        start += len(v)
        keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])  # collapsed at `scale`
        geom: dict = {"type": "CompositeSurface" if kind == "TINRelief" else "MultiSurface", "lod": lod,
                      "boundaries": [[[int(a), int(b), int(c)]] for a, b, c in f[keep]]}
        if part.face_labels is not None and kind.startswith("Building"):
            labs = part.face_labels[keep]
            kinds = sorted({int(x) for x in labs if int(x) in LABEL_SURFACES})
            if kinds:
                slot = {lab: k for k, lab in enumerate(kinds)}
                geom["semantics"] = {"surfaces": [{"type": LABEL_SURFACES[lab]} for lab in kinds],
                                     "values": [slot.get(int(x)) for x in labs]}
        oid, k = part.name, 1
        while oid in names:
            oid, k = f"{part.name}_{k}", k + 1
        names.add(oid)
        objects[oid] = {"type": kind, "geometry": [geom]}
    lo, hi = uniq.min(0) * scale + translate, uniq.max(0) * scale + translate
    doc = {"type": "CityJSON", "version": "2.0",
           "transform": {"scale": [scale] * 3, "translate": translate.tolist()},
           "metadata": {"referenceSystem": f"https://www.opengis.net/def/crs/EPSG/0/{epsg}",
                        "geographicalExtent": [round(float(x), 3) for x in (*lo, *hi)]},
           "CityObjects": objects, "vertices": uniq.tolist()}
    if title:
        doc["metadata"]["title"] = title
    write_text_atomic(path, json.dumps(doc, separators=(",", ":")) + "\n")
