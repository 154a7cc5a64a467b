"""Streaming a map too large to hold: the tiles near a camera, loaded on demand under a memory cap.

>>> ts = TiledScene.open(["city/tileset.json"], GeoFrame(crs, origin), memory_cap_bytes=4 << 30)
>>> scene = ts.scene_near(camera_centre, camera)   # a MeshScene of the tiles within radius_m
>>> ts.resident_bytes, ts.stats                    # bytes of loaded arrays; loads, hits, evictions

A :class:`TileTree` is the light index of a map: one :class:`TileEntry` per tile with an
axis-aligned box in the map's *local* frame, a geometric error and children, and no
geometry. It comes from a 3D Tiles tileset (:func:`~meshloc.meshes.tiles3d.read_tile_index`;
volumes mapped corner by corner into the local frame) or from plain mesh files (a "tile
folder" of OBJ / PLY / GLB files: each file one leaf tile, its box found by loading it once
and kept in ``.meshloc-tiles.json`` beside it, or in memory where the folder is read-only).

Selection (:meth:`TiledScene.select`) walks the tree from its roots: a tile farther than
``radius_m`` from the query (a point, or a box such as the cell a group of cameras stands
in) is culled; a tile is refined into its children when its geometric error, projected at
its distance for the camera's focal length, exceeds ``max_screen_error_px`` (the 3D Tiles
screen-space-error rule ``sse = error * focal / distance``; a tile without content is
always refined, and without a camera the finest level is used). Box distances make a
selection conservative for every camera inside the query box: every tile within
``radius_m`` of any of them is loaded, at a level at least as fine as each would pick.

Loading reproduces :func:`meshloc.meshes.io.load_scene` arithmetic exactly (float64 to the
CRS, minus the origin, then float32), so a streamed scene's parts are the fully loaded
scene's parts, and its renders equal the full scene's wherever the surface seen lies
within ``radius_m``.

Memory: tile arrays live in a byte-counted LRU (:attr:`TiledScene.resident_bytes`). Before a
selection is served, least recently used tiles outside it are evicted until the resident
bytes plus ``overhead_per_face`` times the selection's faces (what a renderer built on it
will add: merged buffers, normals, BVH) fit ``memory_cap_bytes``; a selection that cannot
fit raises :class:`~meshloc.errors.InputError`. The union scene of the last selection is
kept (``scene_cache`` of them: more than one keeps arrays alive that the byte count no longer
sees); the caller drops its renderer before asking for another scene, or the arrays it holds
cannot be freed.

Ray casting (:meth:`TiledScene.caster_for`): each resident tile keeps its own
:class:`~renderers.raycast.RayCaster`, built the first time a selection needs it and counted
in its bytes (``overhead_per_face`` per face), and a selection is traced as a
:class:`~renderers.raycast.TiledCaster` over them. Moving on to the next selection then costs
the BVHs of the tiles it adds, not one BVH over every tile it holds: at 3.7 M faces (38
tiles) one BVH takes ~4.5 s to build, a whole map build's worth of new selections minutes.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.geo import GeoFrame
from meshloc.geometry.scene import SEMANTIC_LABELS, MeshPart, MeshScene
from meshloc.meshes import tiles3d
from meshloc.meshes.raw import RawPart
from meshloc.util.files import write_json_atomic

PathLike = str | Path
INDEX_NAME = ".meshloc-tiles.json"  # a tile folder's light index (hidden: not listed as a mesh file)
INDEX_VERSION = 1
BOX_PAD = (0.05, 1e-3)  # m, and a fraction of the extent: volumes mapped ECEF -> CRS bend a little
ECEF_RADII = (6.2e6, 6.5e6)  # a root volume centred this far from the earth's centre is earth-centred


# ---------------------------------------------------------------------------- the light index
@dataclass(frozen=True, eq=False)
class TileEntry:
    """One tile of a :class:`TileTree`: where it is (local frame), how coarse, and its children."""

    key: str
    lo: np.ndarray  # (3,) float64 local-frame box
    hi: np.ndarray
    geometric_error: float  # m; 0 for leaves
    refine: str  # "REPLACE" or "ADD"
    children: tuple[int, ...]
    has_content: bool
    load: Callable[[], list[MeshPart]]  # the tile's parts, local frame, float32


@dataclass(eq=False)
class TileTree:
    tiles: list[TileEntry]
    roots: tuple[int, ...]
    frame: GeoFrame
    label_names: dict[int, str] = field(default_factory=lambda: dict(SEMANTIC_LABELS))
    source: list[str] = field(default_factory=list)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) local box of the tiles with content."""
        boxes = [(t.lo, t.hi) for t in self.tiles if t.has_content]
        if not boxes:
            raise InputError(None, "the tiles hold no mesh content")
        return np.stack([np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)])


def box_distance(lo: np.ndarray, hi: np.ndarray, qlo: np.ndarray, qhi: np.ndarray) -> float:
    """Euclidean distance between two axis-aligned boxes (0 when they touch); inf bounds allowed."""
    gap = np.maximum(np.maximum(lo - qhi, qlo - hi), 0.0)
    return float(np.sqrt(np.sum(gap * gap)))


def open_tiles(paths: PathLike | Iterable[PathLike], frame: GeoFrame, root: PathLike | None = None,
               allow_outside_paths: bool = False, cache_index: bool = True) -> TileTree:
    """The light index of mesh files, tile folders and tilesets (what ``load_scene`` would load)."""
    from meshloc.meshes.io import mesh_files, mesh_format

    tiles: list[TileEntry] = []
    roots: list[int] = []
    labels: dict[int, str] = {}
    plain: list[Path] = []
    files = mesh_files(paths)
    for f in files:
        if mesh_format(f) == "3dtiles":
            index = tiles3d.read_tile_index(f, root, allow_outside_paths)
            roots.append(_add_tileset(tiles, index, frame))
            labels.update(tiles3d.TILESET_LABELS)
        else:
            plain.append(f)
    for f, box in zip(plain, _file_boxes(plain, frame, root, allow_outside_paths, cache_index)):
        roots.append(len(tiles))
        tiles.append(TileEntry(f.name, box[0], box[1], 0.0, "REPLACE", (), True,
                               _file_loader(f, frame, root, allow_outside_paths)))
        labels.update(box[2])
    return TileTree(tiles, tuple(roots), frame, labels or dict(SEMANTIC_LABELS), [str(f) for f in files])


def _add_tileset(out: list[TileEntry], index: tiles3d.TileIndex, frame: GeoFrame) -> int:
    """Append a tileset's tiles (boxes mapped to the local frame); returns its root's position."""
    base = len(out)
    root = index.tiles[0].volume
    r = float(np.linalg.norm(root.center))
    ecef = ECEF_RADII[0] < r < ECEF_RADII[1] and \
        tiles3d.ECEF_HEIGHTS[0] < GeoFrame().ecef_to_wgs84(root.center).alt < tiles3d.ECEF_HEIGHTS[1]
    if ecef and frame.crs is None:
        raise InputError(index.path, "tiles are earth-centred (ECEF); a CRS is needed to bring them into a local frame")
    from meshloc.meshes.io import CRS_COORD_THRESHOLD

    shift = ecef or bool(np.any(np.abs(_corners(root)) > CRS_COORD_THRESHOLD))
    to_crs = GeoFrame(frame.crs) if ecef else None  # origin 0: the same arithmetic as load_tileset
    origin = frame.origin

    def local(v: np.ndarray) -> np.ndarray:
        v = to_crs.ecef_to_local(v) if to_crs is not None else v
        return v - origin if shift else v

    for t in index.tiles:
        c = local(_corners(t.volume))
        lo, hi = c.min(0), c.max(0)
        pad = BOX_PAD[0] + BOX_PAD[1] * float(np.max(hi - lo))
        out.append(TileEntry(t.key, lo - pad, hi + pad, t.geometric_error, t.refine,
                             tuple(base + k for k in t.children), bool(t.contents),
                             _tile_loader(index, t, local)))
    return base


def _corners(v: tiles3d.BoundingVolume) -> np.ndarray:
    """The 8 corners of a volume's box (a sphere's: the box around it), tileset frame."""
    signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], np.float64)
    return v.center + signs @ v.half_axes.T


def _tile_loader(index: tiles3d.TileIndex, tile: tiles3d.Tile, local) -> Callable[[], list[MeshPart]]:
    def load() -> list[MeshPart]:
        return [_to_part(p, local(p.vertices)) for p in tiles3d.load_tile(index, tile)]
    return load


def _to_part(rp: RawPart, v: np.ndarray) -> MeshPart:
    return MeshPart(name=rp.name, vertices=v.astype(np.float32), faces=rp.faces, uv=rp.uv, texture=rp.texture,
                    colors=rp.colors, face_colors=rp.face_colors, face_labels=rp.face_labels)


def _file_loader(f: Path, frame: GeoFrame, root, allow_outside: bool) -> Callable[[], list[MeshPart]]:
    def load() -> list[MeshPart]:
        from meshloc.meshes.io import load_scene

        return load_scene([f], origin=frame.origin, crs=frame.crs, root=root, allow_outside_paths=allow_outside).parts
    return load


def _file_boxes(files: list[Path], frame: GeoFrame, root, allow_outside: bool,
                cache: bool) -> list[tuple[np.ndarray, np.ndarray, dict[int, str]]]:
    """Local boxes of plain mesh files, from each folder's index file when it is current."""
    from meshloc.meshes.io import load_scene

    out = []
    folders: dict[Path, dict] = {}
    dirty: set[Path] = set()
    for f in files:
        idx = folders.setdefault(f.parent, _read_index(f.parent) if cache else {})
        st = f.stat()
        stamp = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "origin": frame.origin.tolist(), "crs": frame.crs}
        e = idx.get(f.name)
        if not (isinstance(e, dict) and all(e.get(k) == v for k, v in stamp.items())):
            s = load_scene([f], origin=frame.origin, crs=frame.crs, root=root, allow_outside_paths=allow_outside)
            b = s.bounds
            e = dict(stamp, lo=b[0].tolist(), hi=b[1].tolist(), faces=int(s.n_faces),
                     labels={str(k): v for k, v in s.label_names.items()})
            idx[f.name] = e
            dirty.add(f.parent)
        out.append((np.asarray(e["lo"], np.float64), np.asarray(e["hi"], np.float64),
                    {int(k): v for k, v in e.get("labels", {}).items()}))
    for d in dirty if cache else ():
        try:
            write_json_atomic(d / INDEX_NAME, {"version": INDEX_VERSION, "files": folders[d]})
        except OSError:
            pass  # a read-only folder: the index stays in memory for this process
    return out


def _read_index(folder: Path) -> dict:
    try:
        d = json.loads((folder / INDEX_NAME).read_text())
    except (OSError, ValueError):
        return {}
    return d.get("files", {}) if isinstance(d, dict) and d.get("version") == INDEX_VERSION else {}


# ---------------------------------------------------------------------------- the streamed scene
@dataclass
class TileStats:
    loads: int = 0  # tiles read from disk
    hits: int = 0  # tiles a selection found loaded
    evictions: int = 0
    scenes: int = 0  # union scenes built
    load_s: float = 0.0
    peak_bytes: int = 0  # highest resident bytes (tile arrays, and the tiles' casters)
    casters: int = 0  # tile casters built (caster_for)
    caster_s: float = 0.0


@dataclass(frozen=True)
class Selection:
    tiles: tuple[int, ...]  # tile positions, in tree order

    def __len__(self) -> int:
        return len(self.tiles)


def part_bytes(p: MeshPart) -> int:
    arrays = (p.vertices, p.faces, p.uv, p.texture, p.colors, p.face_colors, p.face_labels)
    return int(sum(a.nbytes for a in arrays if a is not None))


def focal_px(camera) -> float | None:
    """Pixels per radian at the image centre: the larger focal length, or width / 2 pi for panoramas."""
    if camera is None:
        return None
    from renderers.camera import CameraModel

    c = CameraModel.of(camera)
    return c.width / (2 * np.pi) if c.is_panorama else max(c.fx, c.fy)


class TiledScene:
    """Scenes of the tiles near a point or box, from a :class:`TileTree`, under a memory cap."""

    def __init__(self, tree: TileTree, memory_cap_bytes: int | None = None, radius_m: float = 200.0,
                 max_screen_error_px: float = 4.0, overhead_per_face: float = 0.0, scene_cache: int = 1) -> None:
        if memory_cap_bytes is not None and memory_cap_bytes <= 0:
            raise InputError(None, f"memory cap must be positive, got {memory_cap_bytes}")
        if not radius_m > 0 or not max_screen_error_px > 0:
            raise InputError(None, f"radius ({radius_m}) and screen-space error ({max_screen_error_px}) must be positive")
        self.tree = tree
        self.cap = memory_cap_bytes
        self.radius_m = float(radius_m)
        self.max_sse = float(max_screen_error_px)
        self.overhead_per_face = float(overhead_per_face)
        self.stats = TileStats()
        self._tiles: OrderedDict[int, tuple[list[MeshPart], int, int]] = OrderedDict()  # parts, bytes, faces
        self._casters: dict[int, tuple[str, object]] = {}  # tile -> (engine, RayCaster), its bytes in _tiles
        self._resident = 0
        self._scenes: OrderedDict[Selection, MeshScene] = OrderedDict()
        self._scene_cache = max(1, int(scene_cache))

    @classmethod
    def open(cls, paths: PathLike | Iterable[PathLike], frame: GeoFrame, *, root: PathLike | None = None,
             allow_outside_paths: bool = False, cache_index: bool = True, **kw) -> "TiledScene":
        return cls(open_tiles(paths, frame, root, allow_outside_paths, cache_index), **kw)

    @property
    def resident_bytes(self) -> int:
        return self._resident

    @property
    def bounds(self) -> np.ndarray:
        return self.tree.bounds

    def select(self, lo, hi=None, camera=None, radius_m: float | None = None) -> Selection:
        """The tiles to draw for cameras in the box ``lo``..``hi`` (a point when ``hi`` is None)."""
        qlo = np.asarray(lo, np.float64).reshape(3)
        qhi = qlo if hi is None else np.asarray(hi, np.float64).reshape(3)
        radius = self.radius_m if radius_m is None else float(radius_m)
        f = focal_px(camera)
        out: list[int] = []
        stack = list(reversed(self.tree.roots))
        while stack:
            i = stack.pop()
            t = self.tree.tiles[i]
            d = box_distance(t.lo, t.hi, qlo, qhi)
            if d > radius:
                continue
            refine = bool(t.children) and (not t.has_content or f is None or d <= 0
                                           or t.geometric_error * f / d > self.max_sse)
            if t.has_content and (not refine or t.refine == "ADD"):
                out.append(i)
            if refine:
                stack.extend(reversed(t.children))
        return Selection(tuple(out))

    def scene_near(self, center, camera=None, radius_m: float | None = None) -> MeshScene:
        """The scene of the tiles within the radius of ``center`` (local frame), LOD for ``camera``."""
        return self.scene_for(self.select(center, None, camera, radius_m))

    def scene_in_box(self, lo, hi, camera=None, radius_m: float | None = None) -> MeshScene:
        return self.scene_for(self.select(lo, hi, camera, radius_m))

    def scene_for(self, sel: Selection, tile_casters: bool = False) -> MeshScene:
        """The union of the selected tiles' parts (cached), loading what is missing first.

        The budget reserves ``overhead_per_face`` for every face of the selection (a renderer
        built over the union), or with ``tile_casters`` only for the tiles whose own caster
        :meth:`caster_for` has yet to build.
        """
        if sel in self._scenes:
            self._scenes.move_to_end(sel)
            self.stats.hits += len(sel)
            for i in sel.tiles:
                self._tiles.move_to_end(i)
            return self._scenes[sel]
        while len(self._scenes) >= self._scene_cache:  # drop old unions first: their arrays may go
            self._scenes.popitem(last=False)
        for i in sel.tiles:  # the selection's loaded tiles become the most recent: never evicted for it
            if i in self._tiles:
                self._tiles.move_to_end(i)
                self.stats.hits += 1
        pinned = set(sel.tiles)
        for i in sel.tiles:
            if i not in self._tiles:
                self._load(i, pinned, tile_casters)
        self._fit(pinned, tile_casters)
        parts = [dataclasses.replace(p) for i in sel.tiles for p in self._tiles[i][0]]  # own face offsets
        t = self.tree
        scene = MeshScene(parts=parts, origin=t.frame.origin, crs=t.frame.crs, label_names=dict(t.label_names),
                          source=list(t.source))
        self._scenes[sel] = scene
        self.stats.scenes += 1
        return scene

    def caster_for(self, sel: Selection, engine: str = "embree"):
        """A :class:`~renderers.raycast.TiledCaster` of the selection, in the face order of
        ``scene_for(sel)``: each tile's own caster, built once while the tile stays resident."""
        from renderers.raycast import RayCaster, TiledCaster
        from renderers.mesh import Mesh

        if sel not in self._scenes or any(i not in self._tiles for i in sel.tiles):
            self.scene_for(sel, tile_casters=True)  # loads and fits (a renderer asked first: already done)
        casters = []
        for i in sel.tiles:
            have = self._casters.get(i)
            if have is None or have[0] != engine:
                t0 = time.perf_counter()
                parts, nbytes, faces = self._tiles[i]
                caster = RayCaster(Mesh([dataclasses.replace(p) for p in parts]), engine=engine)
                if have is None:  # its bytes were reserved by scene_for; now they are resident
                    extra = int(self.overhead_per_face * faces)
                    self._tiles[i] = (parts, nbytes + extra, faces)
                    self._resident += extra
                    self.stats.peak_bytes = max(self.stats.peak_bytes, self._resident)
                self._casters[i] = (engine, caster)
                self.stats.casters += 1
                self.stats.caster_s += time.perf_counter() - t0
            casters.append(self._casters[i][1])
        return TiledCaster(casters)

    def faces(self, sel: Selection) -> int:
        """Faces of the selection's loaded tiles."""
        return sum(self._tiles[i][2] for i in sel.tiles if i in self._tiles)

    def _load(self, i: int, pinned: set[int], tile_casters: bool = False) -> None:
        t0 = time.perf_counter()
        parts = self.tree.tiles[i].load()
        nbytes = sum(part_bytes(p) for p in parts)
        self._tiles[i] = (parts, nbytes, sum(p.n_faces for p in parts))
        self._resident += nbytes
        self.stats.loads += 1
        self.stats.load_s += time.perf_counter() - t0
        self._fit(pinned, tile_casters)
        self.stats.peak_bytes = max(self.stats.peak_bytes, self._resident)

    def _fit(self, pinned: set[int], tile_casters: bool = False) -> None:
        """Evict unpinned tiles, least recent first, until the budget holds; fail if it cannot."""
        if self.cap is None:
            return
        faces = sum(self._tiles[i][2] for i in pinned if i in self._tiles and not (tile_casters and i in self._casters))
        need = self.overhead_per_face * faces
        for i in [k for k in self._tiles if k not in pinned]:
            if self._resident + need <= self.cap:
                break
            self._resident -= self._tiles.pop(i)[1]
            self._casters.pop(i, None)
            self.stats.evictions += 1
        if self._resident + need > self.cap:
            raise InputError(None, f"the tiles within {self.radius_m:g} m need {(self._resident + need) / 2**20:.1f} "
                                   f"MiB with their renderer, over the mesh memory cap of {self.cap / 2**20:.1f} MiB; "
                                   "raise the cap or lower the streaming radius")

    def clear(self) -> None:
        self._scenes.clear()
        self._tiles.clear()
        self._casters.clear()
        self._resident = 0


def parse_bytes(text: str | int | None) -> int | None:
    """'4GiB', '512MiB', '2G', '1e9' or an int -> bytes (None stays None); an InputError otherwise."""
    if text is None or isinstance(text, int):
        return text
    s = str(text).strip()
    units = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9, "t": 1e12, "tb": 1e12,
             "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}
    num = s.rstrip("bBiIkKmMgGtT ")
    unit = s[len(num):].strip().lower()
    try:
        value = float(num) * units[unit]
    except (ValueError, KeyError):
        raise InputError(None, f"memory size {text!r}: expected a number with an optional unit (4GiB, 512MiB, 2GB)") from None
    if not np.isfinite(value) or value <= 0:
        raise InputError(None, f"memory size {text!r} must be positive")
    return int(value)


__all__ = ["INDEX_NAME", "Selection", "TileEntry", "TileStats", "TileTree", "TiledScene", "box_distance", "focal_px",
           "open_tiles", "parse_bytes", "part_bytes"]
