"""3D Tiles 1.0 / 1.1 in: the tile tree as an index, and the meshes of one level of detail.

>>> index = read_tile_index("city/tileset.json")      # tiles, volumes, errors; no geometry read
>>> [t.key for t in index.select()]                   # the finest tiles (the default of load_tileset)
>>> raw = load_tileset("city/tileset.json", crs="EPSG:32633", max_error=2.0)

The index (:class:`TileIndex`) is separate from the geometry so that a streaming scene can
pick tiles by distance (:meth:`BoundingVolume.distance`) and load them one at a time
(:func:`load_tile`). Every tile carries its composed ``transform`` (tile frame -> tileset
frame: the root's and every ancestor's transform, external tilesets included), its bounding
volume in the tileset frame and its ``geometricError``. A camera in a map's local frame
goes to the tileset frame of an earth-centred tileset by ``GeoFrame.local_to_ecef``.

A glTF vertex reaches the tileset frame as
``tile.transform @ translate(RTC_CENTER or CESIUM_RTC) @ Y_UP_TO_Z_UP @ node matrix``
(``asset.gltfUpAxis`` may say Z or X instead), in float64. Georeferenced tilesets are in
earth-centred coordinates (ECEF, EPSG:4978); :func:`load_tileset` takes them through
:class:`~meshloc.geometry.geo.GeoFrame` (WGS84, ellipsoidal height) to CRS coordinates,
still in float64, and :func:`meshloc.meshes.io.load_scene` subtracts the origin before the
float32 cast. Whether a tileset is earth-centred is decided from its vertices: their
ellipsoidal heights lie within [-1 km, 10 km] (a CRS coordinate near the earth's radius
is then some 50 km below the ellipsoid).

Every file a tileset names must lie inside ``root`` (the dataset folder, or the tileset's
own folder) unless ``allow_outside``; remote and ``data:`` URIs are refused.

Libraries: trimesh reads the glTF (GLB in b3dm, .glb / .gltf content; Draco through
DracoPy), pyproj (through GeoFrame) maps ECEF to the CRS. Written here, because no
maintained library does it without heavy dependencies (py3dtiles pulls numba and pins
numpy): the tileset walk (transforms, external tilesets, refinement), the bounding volumes,
and the b3dm / cmpt headers (fixed-size fields, with Cesium's two legacy b3dm layouts).
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import unquote

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.geo import GeoFrame, enu_to_ecef
from meshloc.geometry.scene import SEMANTIC_LABELS
from meshloc.meshes import feature_classes, gltf
from meshloc.meshes.raw import RawFile, RawPart, one_line, raw_part

PathLike = str | Path

Y_UP_TO_Z_UP = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64)
X_UP_TO_Z_UP = np.array([[0, 0, -1, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64)
UP_AXES = {"Y": Y_UP_TO_Z_UP, "Z": np.eye(4), "X": X_UP_TO_Z_UP}
SUPPORTED_EXTENSIONS = ("3DTILES_content_gltf",)  # required tileset extensions read here
MESH_MAGICS = (b"glTF", b"b3dm", b"cmpt")
ECEF_HEIGHTS = (-1000.0, 10000.0)  # ellipsoidal heights (m) that mark earth-centred vertices
# label names of every tileset: node-name labels (indoor words) and feature classes, disjoint ids
TILESET_LABELS: dict[int, str] = SEMANTIC_LABELS | feature_classes.TILE_LABELS
_LEGACY = 570425344  # a b3dm length this large is JSON text: one of Cesium's legacy headers


# ---------------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class BoundingVolume:
    """A tile's volume in the tileset frame, as an oriented box (a sphere when ``kind`` is one).

    A ``region`` (radians and heights, EPSG:4979) is kept in ``region`` and represented by
    the east-north-up box that holds its corners, edges and centre at both heights, so
    distance and containment are one cheap computation for every kind (conservative for
    regions: the box is a little larger than the region).
    """

    kind: str  # "box", "sphere" or "region"
    center: np.ndarray  # (3,)
    half_axes: np.ndarray  # (3, 3) box half-axes as columns (sphere: radius * identity)
    radius: float = 0.0  # sphere only
    region: tuple[float, ...] | None = None  # west, south, east, north, min height, max height

    def distance(self, point) -> float:
        """Euclidean distance (tileset units) from a point to the volume; 0 inside."""
        p = np.asarray(point, np.float64).reshape(3) - self.center
        if self.kind == "sphere":
            return max(0.0, float(np.linalg.norm(p)) - self.radius)
        axes, lengths = _box_frame(self.half_axes)
        return float(np.linalg.norm(np.maximum(np.abs(axes.T @ p) - lengths, 0.0)))

    def contains(self, point, tol: float = 1e-6) -> bool:
        return self.distance(point) <= tol


@dataclass(frozen=True, eq=False)
class Tile:
    key: str  # child indices from the root, "0.2.1" (an external tileset's root adds ".x0")
    volume: BoundingVolume
    geometric_error: float
    refine: str  # "REPLACE" or "ADD" (inherited when the tile does not say)
    transform: np.ndarray  # (4, 4) float64, tile frame -> tileset frame
    contents: tuple[Path, ...]  # mesh files (external tilesets are expanded into children)
    parent: int | None
    children: tuple[int, ...]
    up_axis: str  # the glTF up axis of the tileset that declares the tile
    source: Path  # that tileset's JSON file


@dataclass(eq=False)
class TileIndex:
    path: Path
    root: Path  # every file lies inside it (unless allow_outside)
    tiles: list[Tile]  # tiles[0] is the root; parents come before their children
    allow_outside: bool = False

    def select(self, max_error: float | None = None) -> list[Tile]:
        """The tiles with content drawn at a geometric-error threshold (None: the finest level).

        A tile whose ``geometricError`` exceeds ``max_error`` is refined: its children replace
        it (``REPLACE``) or are added to it (``ADD``); a tile without children is never refined,
        one without content always is (the tile of an external tileset, as CesiumJS does; an
        empty tile would draw nothing).
        """
        out: list[Tile] = []
        stack = [0]
        while stack:
            t = self.tiles[stack.pop()]
            refine = bool(t.children) and (max_error is None or t.geometric_error > max_error or not t.contents)
            if t.contents and (not refine or t.refine == "ADD"):
                out.append(t)
            if refine:
                stack.extend(reversed(t.children))
        return out


# ---------------------------------------------------------------------------- the index
def read_tile_index(path: PathLike, root: PathLike | None = None, allow_outside: bool = False) -> TileIndex:
    """Walk a tileset (and the external tilesets it names) into a :class:`TileIndex`.

    Content files are checked to exist and to lie inside ``root`` (default: the tileset's
    folder) but not read.
    """
    path = Path(path)
    root = (Path(root) if root is not None else path.parent).resolve()
    walker = _Walker(root, allow_outside, GeoFrame())
    walker.tileset(_inside(path, path, root, allow_outside, "tileset"), np.eye(4), None, "0", "REPLACE", ())
    return TileIndex(path, root, walker.tiles, allow_outside)


class _Walker:
    def __init__(self, root: Path, allow_outside: bool, geo) -> None:
        self.root, self.allow_outside, self.geo = root, allow_outside, geo
        self.tiles: list[Tile | None] = []

    def tileset(self, path: Path, T: np.ndarray, parent: int | None, key: str, refine: str,
                chain: tuple[Path, ...]) -> int:
        if path in chain:
            raise InputError(chain[-1], f"external tileset '{path.name}' refers back to itself")
        js = _read_json(path)
        if not isinstance(js, dict) or not isinstance(js.get("asset"), dict) or not isinstance(js.get("root"), dict):
            raise InputError(path, "not a 3D Tiles tileset (needs 'asset' and 'root' objects)")
        version = str(js["asset"].get("version", ""))
        if not (version.startswith("1.") or version == "0.0"):
            raise InputError(path, f"unknown 3D Tiles version {version!r} (1.0 and 1.1 are read)")
        for ext in js.get("extensionsRequired") or []:
            if ext not in SUPPORTED_EXTENSIONS:
                raise InputError(path, f"tileset requires extension '{ext}', which is not supported "
                                       f"(supported: {', '.join(SUPPORTED_EXTENSIONS)})")
        up = str(js["asset"].get("gltfUpAxis", "Y")).upper()
        if up not in UP_AXES:
            raise InputError(path, f"asset.gltfUpAxis must be X, Y or Z, got {up!r}")
        return self.tile(js["root"], path, T, parent, key, refine, up, chain + (path,))

    def tile(self, js, src: Path, T_parent: np.ndarray, parent: int | None, key: str, refine: str, up: str,
             chain: tuple[Path, ...]) -> int:
        where = f"tile {key}"
        if not isinstance(js, dict):
            raise InputError(src, f"{where} is not a JSON object")
        if "implicitTiling" in js:
            raise InputError(src, f"{where} uses implicit tiling, which is not supported")
        T = T_parent @ _matrix(js.get("transform"), src, where)
        refine = str(js.get("refine", refine)).upper()
        if refine not in ("REPLACE", "ADD"):
            raise InputError(src, f"{where}: refine must be REPLACE or ADD, got {js.get('refine')!r}")
        err = js.get("geometricError")
        if not isinstance(err, (int, float)) or isinstance(err, bool) or not np.isfinite(err) or err < 0:
            raise InputError(src, f"{where}: geometricError must be a number >= 0, got {err!r}")
        volume = _volume(js.get("boundingVolume"), T, src, where, self.geo)
        idx = len(self.tiles)
        self.tiles.append(None)
        contents, external = [], []
        items = js.get("contents") or ([js["content"]] if isinstance(js.get("content"), dict) else [])
        for c in items:
            uri = c.get("uri", c.get("url")) if isinstance(c, dict) else None
            if not isinstance(uri, str) or not uri:
                raise InputError(src, f"{where}: content has no 'uri'")
            f = self.resolve(uri, src, where)
            (external if _is_tileset(f) else contents).append(f)
        children = []
        for k, f in enumerate(external):  # an external tileset's root is a child of this tile
            children.append(self.tileset(f, T, idx, f"{key}.x{k}", refine, chain))
        kids = js.get("children") or []
        if not isinstance(kids, list):
            raise InputError(src, f"{where}: children must be a list")
        for k, child in enumerate(kids):
            children.append(self.tile(child, src, T, idx, f"{key}.{k}", refine, up, chain))
        self.tiles[idx] = Tile(key, volume, float(err), refine, T, tuple(contents), parent, tuple(children), up, src)
        return idx

    def resolve(self, uri: str, src: Path, where: str) -> Path:
        low = uri.lower()
        if low.startswith(("http:", "https:", "//")) or uri.startswith("/"):
            raise InputError(src, f"{where}: content '{uri[:80]}' is remote; only local files are read")
        if low.startswith("data:"):
            raise InputError(src, f"{where}: embedded (data:) content is not supported")
        f = src.parent / unquote(uri.split("?", 1)[0].split("#", 1)[0])
        if not f.is_file():
            raise InputError(src, f"{where}: content '{uri}' not found ({f})")
        return _inside(f, src, self.root, self.allow_outside, f"{where}: content '{uri}'")


def _inside(f: Path, src: Path, root: Path, allow: bool, what: str) -> Path:
    real = f.resolve()
    if not allow and not real.is_relative_to(root):
        raise InputError(src, f"{what} lies outside {root} (pass --allow-outside-paths, or allow_outside_paths=True, to read it)")
    return real


def _is_tileset(f: Path) -> bool:
    if f.suffix.lower() in (".json", ".gltf"):
        return f.suffix.lower() == ".json"
    with open(f, "rb") as fh:
        head = fh.read(4096).lstrip()
    return head[:1] == b"{" and b'"asset"' in head and b'"root"' in head


def _read_json(path: Path):
    try:
        return json.loads(path.read_bytes())
    except OSError as e:
        raise InputError(path, f"cannot read: {one_line(e)}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(path, f"not valid JSON: {one_line(e)}") from None


def _matrix(m, src: Path, where: str) -> np.ndarray:
    """A tile ``transform``: 16 numbers, column-major (glTF's order)."""
    if m is None:
        return np.eye(4)
    a = np.asarray(m, dtype=object).reshape(-1)
    if a.size != 16 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in a):
        raise InputError(src, f"{where}: transform must be 16 numbers")
    T = np.asarray(a, np.float64).reshape(4, 4).T
    if not np.all(np.isfinite(T)) or not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(src, f"{where}: transform must be a finite affine matrix")
    return T


def _volume(js, T: np.ndarray, src: Path, where: str, geo) -> BoundingVolume:
    def numbers(key: str, n: int) -> np.ndarray:
        v = js[key]
        if not isinstance(v, list) or len(v) != n or not all(isinstance(x, (int, float)) for x in v):
            raise InputError(src, f"{where}: boundingVolume.{key} must be {n} numbers")
        return np.asarray(v, np.float64)

    if not isinstance(js, dict):
        raise InputError(src, f"{where} has no boundingVolume")
    if "box" in js:
        b = numbers("box", 12)
        c = T[:3, :3] @ b[:3] + T[:3, 3]
        return BoundingVolume("box", c, T[:3, :3] @ b[3:].reshape(3, 3).T)
    if "sphere" in js:
        s = numbers("sphere", 4)
        r = s[3] * float(np.linalg.norm(T[:3, :3], 2))  # the largest scale of the transform
        return BoundingVolume("sphere", T[:3, :3] @ s[:3] + T[:3, 3], np.eye(3) * r, radius=r)
    if "region" in js:  # geographic: not affected by transforms
        w, s, e, n, h0, h1 = numbers("region", 6)
        if e < w:
            e += 2 * np.pi  # crosses the antimeridian
        lon, lat, h = np.meshgrid(np.linspace(w, e, 5), np.linspace(s, n, 5), [h0, h1])
        pts = geo.wgs84_to_ecef(np.degrees(lat).ravel(), np.degrees(lon).ravel(), h.ravel())
        axes = enu_to_ecef(np.degrees((s + n) / 2), np.degrees((w + e) / 2))[:3, :3]
        q = (pts - pts.mean(0)) @ axes
        lo, hi = q.min(0), q.max(0)
        center = pts.mean(0) + axes @ ((lo + hi) / 2)
        return BoundingVolume("region", center, axes * ((hi - lo) / 2), region=(w, s, e, n, h0, h1))
    raise InputError(src, f"{where}: boundingVolume needs a box, a sphere or a region")


def _box_frame(half_axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes (columns) and half-lengths of a box; a flat box's missing axes are completed."""
    lengths = np.linalg.norm(half_axes, axis=0)
    ok = lengths > 1e-12
    axes = np.zeros((3, 3))
    axes[:, ok] = half_axes[:, ok] / lengths[ok]
    if not ok.all():
        known = axes[:, ok]
        null = np.linalg.svd(known.T)[2][known.shape[1]:] if ok.any() else np.eye(3)
        axes[:, ~ok] = null[: (~ok).sum()].T
    return axes, lengths


# ---------------------------------------------------------------------------- content
def load_tile(index: TileIndex, tile: Tile) -> list[RawPart]:
    """The meshes of one tile in the tileset frame (float64, ECEF for georeferenced tilesets)."""
    parts: list[RawPart] = []
    for f in tile.contents:
        name = f.relative_to(index.root).as_posix() if f.is_relative_to(index.root) else f.name
        if f.suffix.lower() == ".gltf" or _head(f)[:1] == b"{":
            _check_gltf_uris(f, index)
            parts += _gltf_parts(f, None, tile, None, name)
        else:
            for glb, rtc, batch in _glbs(f.read_bytes(), f):
                parts += _gltf_parts(f, glb, tile, rtc, name, batch)
    return parts


def _head(f: Path) -> bytes:
    with open(f, "rb") as fh:
        return fh.read(4)


def _translation(t) -> np.ndarray:
    T = np.eye(4)
    if t is not None:
        T[:3, 3] = t
    return T


def _glbs(data: bytes, path: Path) -> list[tuple[bytes, np.ndarray | None, dict | None]]:
    """The GLBs of a content file with their RTC_CENTER and batch table JSON: GLB, b3dm, or cmpt of those."""
    magic = data[:4]
    if magic == b"glTF":
        return [(data, None, None)]
    if magic == b"b3dm":
        return [_b3dm(data, path)]
    if magic == b"cmpt":
        if len(data) < 16:
            raise InputError(path, "cmpt: truncated header")
        n = struct.unpack_from("<I", data, 12)[0]
        out, off = [], 16
        for k in range(n):
            if off + 12 > len(data):
                raise InputError(path, f"cmpt: inner tile {k} is truncated")
            length = struct.unpack_from("<I", data, off + 8)[0]
            out += _glbs(data[off: off + length], path)
            off += length
        return out
    kinds = {b"pnts": "a point cloud (pnts)", b"i3dm": "instanced models (i3dm)", b"vctr": "vector data (vctr)"}
    what = kinds.get(magic, f"of unknown type (magic {magic!r})")
    raise InputError(path, f"tile content is {what}; only meshes (glb, gltf, b3dm, cmpt) are read")


def _b3dm(data: bytes, path: Path) -> tuple[bytes, np.ndarray | None, dict | None]:
    if len(data) < 28:
        raise InputError(path, "b3dm: truncated header")
    _, version, length, ft_json, ft_bin, bt_json, bt_bin = struct.unpack_from("<4s6I", data, 0)
    header = 28
    if bt_json >= _LEGACY:  # [batchLength, batchTableByteLength]
        header, bt_json, bt_bin, ft_json, ft_bin = 20, ft_bin, 0, 0, 0
    elif bt_bin >= _LEGACY:  # [batchTableJsonByteLength, batchTableBinaryByteLength, batchLength]
        header, bt_json, bt_bin, ft_json, ft_bin = 24, ft_json, ft_bin, 0, 0
    if version != 1:
        raise InputError(path, f"b3dm version {version} (1 is read)")
    if length > len(data):
        raise InputError(path, f"b3dm: file is {len(data)} bytes but its header says {length}")
    rtc = None
    if ft_json:
        try:
            ft = json.loads(data[header: header + ft_json])
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(path, f"b3dm: feature table is not valid JSON: {one_line(e)}") from None
        c = ft.get("RTC_CENTER")
        if isinstance(c, dict) and "byteOffset" in c:  # in the binary body, as 3 float32
            start = header + ft_json + int(c["byteOffset"])
            rtc = np.frombuffer(data[start: start + 12], "<f4").astype(np.float64)
        elif c is not None:
            rtc = np.asarray(c, np.float64)
        if rtc is not None and (rtc.shape != (3,) or not np.all(np.isfinite(rtc))):
            raise InputError(path, f"b3dm: RTC_CENTER must be 3 numbers, got {c!r}")
    batch = None
    if bt_json:  # per-feature properties; a class property labels the faces (meshloc.meshes.feature_classes)
        start = header + ft_json + ft_bin
        try:
            batch = json.loads(data[start: start + bt_json])
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(path, f"b3dm: batch table is not valid JSON: {one_line(e)}") from None
    start = header + ft_json + ft_bin + bt_json + bt_bin
    return data[start:length], rtc, batch


def _check_gltf_uris(f: Path, index: TileIndex) -> None:
    """A .gltf tile's buffers and images obey the same folder rule as the tiles."""
    js = _read_json(f)
    for kind in ("buffers", "images"):
        for item in js.get(kind) or []:
            uri = item.get("uri", "") if isinstance(item, dict) else ""
            if isinstance(uri, str) and uri and not uri.startswith("data:"):
                _inside(f.parent / unquote(uri), f, index.root, index.allow_outside, f"{kind[:-1]} '{uri}'")


def _gltf_parts(f: Path, glb: bytes | None, tile: Tile, rtc: np.ndarray | None, name: str,
                batch: dict | None = None) -> list[RawPart]:
    import trimesh

    parsed = gltf.parse_glb(glb, f) if glb is not None else (_read_json(f), None)
    # URIs were checked against the tileset's folder rule (_check_gltf_uris); here: images and extensions
    gltf.check_gltf_images(f, None, True, parsed if glb is not None else None, also=("CESIUM_RTC",))
    cesium_rtc = ((parsed[0].get("extensions") or {}).get("CESIUM_RTC") or {}).get("center")
    if cesium_rtc is not None:  # like RTC_CENTER: in the z-up tile frame
        rtc = (0 if rtc is None else rtc) + np.asarray(cesium_rtc, np.float64).reshape(3)
    T = tile.transform @ _translation(rtc) @ UP_AXES[tile.up_axis]
    try:
        if glb is not None:
            ts = trimesh.load_scene(io.BytesIO(glb), file_type="glb", process=False)
        else:
            ts = trimesh.load_scene(str(f), file_type="gltf", process=False)
    except Exception as e:  # trimesh raises many kinds for bad files
        raise InputError(f, f"cannot read the tile's glTF: {one_line(e)}") from None
    classes = feature_classes.metadata_classes(*parsed, f)
    batch_labels = feature_classes.batch_table_classes(batch)
    if batch_labels is not None:
        classes.setdefault("_BATCHID", batch_labels)
    parts = []
    for node in ts.graph.nodes_geometry:
        T_node, gname = ts.graph[node]
        geom = ts.geometry[gname]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        part = raw_part(geom, T @ np.asarray(T_node, np.float64), f"{name}/{node}", f)
        part.face_labels = feature_classes.face_labels(geom, classes)
        label = gltf.label_from_names(node, gname) if part.face_labels is None else None
        if label is not None:
            part.face_labels = np.full(len(part.faces), label, np.int32)
        parts.append(part)
    return parts


# ---------------------------------------------------------------------------- the scene
def load_tileset(path: PathLike, crs: str | None = None, max_error: float | None = None,
                 root: PathLike | None = None, allow_outside: bool = False,
                 ecef: bool | None = None) -> RawFile:
    """The meshes of the tiles :meth:`TileIndex.select` picks, as one file for ``load_scene``.

    Earth-centred tilesets (``ecef``; None: decided from the vertices, see the module doc)
    come back in CRS coordinates of ``crs`` (required for them); others as they are.
    """
    index = read_tile_index(path, root, allow_outside)
    parts = [p for t in index.select(max_error) for p in load_tile(index, t)]
    if not parts:
        raise InputError(index.path, "tileset has no mesh content at this level of detail")
    if ecef is None:
        ecef = _looks_earth_centred(parts)
    if not ecef:
        return RawFile(index.path, parts, label_names=TILESET_LABELS)
    if crs is None:
        raise InputError(index.path, "tiles are earth-centred (ECEF); a CRS is needed to bring them into a local "
                                     "frame (give crs, or load the tileset through a dataset with a crs)")
    frame = GeoFrame(crs)  # origin 0: local == CRS coordinates
    for p in parts:
        p.vertices = frame.ecef_to_local(p.vertices)
    return RawFile(index.path, parts, crs=crs, in_crs=True, label_names=TILESET_LABELS)


def _looks_earth_centred(parts: list[RawPart]) -> bool:
    v = np.concatenate([p.vertices[:: max(1, len(p.vertices) // 64)] for p in parts])
    r = np.linalg.norm(v, axis=1)
    if r.min() < 6.2e6 or r.max() > 6.5e6:
        return False
    h = GeoFrame().ecef_to_wgs84(v).alt
    return bool(np.all((h > ECEF_HEIGHTS[0]) & (h < ECEF_HEIGHTS[1])))
