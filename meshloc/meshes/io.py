"""Mesh files <-> :class:`~meshloc.geometry.scene.MeshScene`: PLY, OBJ+MTL, GLB/GLTF, folders of tiles,
3D Tiles tilesets and CityJSON city models.

Loading keeps every coordinate in float64 until the shift to the local frame
(``local = crs - origin``) and only then converts to float32, so a map stored at 10^6 m CRS
coordinates keeps sub-millimetre vertex precision. A file is taken to be in CRS coordinates
when ``shift_from_crs=True`` or when its coordinates exceed ``CRS_COORD_THRESHOLD`` (no
local frame is that large, and float32 would already lose centimetres). Files written by
:func:`save_scene` declare their own origin/CRS (PLY comments, GLB scene extras); their
vertices are re-based onto the requested origin in float64.

Appearance: a texture (PBR ``baseColorTexture`` or a simple material image, (H, W, 3) uint8,
UVs in OpenGL convention as trimesh gives them) or vertex/face colours. Material colour
factors are not baked into textures: photogrammetry exports set them inconsistently, and
trimesh gives PLY textures a default diffuse of 0.4 that is not part of the file.

Semantic labels: a PLY face property ``label`` or ``semantic``, or, in GLB/GLTF, the label
table meshloc's writer stores in the extras (node names -> its ids and names), else a node or
mesh name containing floor / ceiling / wall / door / window / opening ("object" is not
matched: exporters name nodes "Object_3"); CityJSON semantic surfaces and object types
(:data:`meshloc.meshes.cityjson.CITYJSON_LABELS`, whose names a scene's ``label_names`` then
holds, over the default table's).

City formats: a ``tileset.json`` (or any ``.json`` holding ``asset`` and ``root``) is a 3D
Tiles tileset, read at its finest level of detail unless ``max_error`` is given
(:mod:`~meshloc.meshes.tiles3d`); earth-centred tiles need the CRS and come in through it.
A ``.city.json`` / ``.cityjson`` (or a ``.json`` whose ``type`` is CityJSON) is a CityJSON
model in its own CRS (:mod:`~meshloc.meshes.cityjson`). A folder holding a ``tileset.json``
is that tileset. Every file a tileset names must lie inside ``root`` (a dataset's folder;
by default the tileset's own) unless ``allow_outside``.

This module holds the entry points, the dispatch on the extension and the origin
handling; trimesh reads every mesh format, and what each needs beyond it (checks, extras, the
writers) lives in :mod:`~meshloc.meshes.ply`, :mod:`~meshloc.meshes.obj`,
:mod:`~meshloc.meshes.gltf`, :mod:`~meshloc.meshes.tiles3d` and :mod:`~meshloc.meshes.cityjson`,
over the records they share in :mod:`~meshloc.meshes.raw`.

Every problem with an input file raises :class:`~meshloc.errors.InputError` naming it.

Confinement: the files a mesh names (glTF buffers and images, OBJ material libraries and
textures, a PLY's TextureFile) must resolve inside ``root`` (a dataset's folder; by default
each mesh file's own folder) unless ``allow_outside_paths``; see :mod:`meshloc.util.paths`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.scene import SEMANTIC_LABELS, MeshPart, MeshScene
from meshloc.meshes import cityjson, feature_classes, gltf, obj, ply, tiles3d
from meshloc.meshes.raw import RawFile, RawPart, check_image_file, one_line, origin_array, raw_part
from meshloc.util.paths import resolve_inside

MESH_EXTENSIONS = (".ply", ".obj", ".glb", ".gltf")
CITY_EXTENSIONS = (".json", ".city.json", ".cityjson")  # 3D Tiles tilesets and CityJSON (see mesh_format)
TILESET_NAME = "tileset.json"
CRS_COORD_THRESHOLD = 1e5  # |coordinate| above this (metres) means "CRS coordinates, not local"

PathLike = str | Path


# ---------------------------------------------------------------------------- public API
def mesh_format(path: PathLike) -> str:
    """'ply', 'obj', 'glb', 'gltf', '3dtiles' or 'cityjson' (by name, a ``.json`` by its content)."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith((".city.json", ".cityjson")):
        return "cityjson"
    ext = path.suffix.lower()
    if ext in MESH_EXTENSIONS:
        return ext[1:]
    if ext == ".json":
        if name == TILESET_NAME:
            return "3dtiles"
        try:
            with open(path, "rb") as f:
                head = f.read(1 << 16)
        except OSError as e:
            raise InputError(path, f"cannot read: {one_line(e)}") from None
        if cityjson.looks_like_cityjson(head):
            return "cityjson"
        if b'"asset"' in head and b'"root"' in head:
            return "3dtiles"
        raise InputError(path, "a .json mesh must be a 3D Tiles tileset or a CityJSON file")
    raise InputError(path, f"unknown mesh format '{path.suffix or path.name}' (expected "
                           f"{', '.join(MESH_EXTENSIONS)}, a 3D Tiles tileset.json or a CityJSON .city.json)")


def mesh_files(paths: PathLike | Iterable[PathLike]) -> list[Path]:
    """Expand files and folders (searched recursively, sorted) into the mesh files to load.

    A folder holding a ``tileset.json`` is that tileset: the tiles under it are not listed.
    """
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not items:
        raise InputError(None, "no mesh files given")
    out: list[Path] = []
    for item in map(Path, items):
        if item.is_dir():
            def hidden(p: Path) -> bool:
                return any(part.startswith(".") for part in p.relative_to(item).parts)

            tilesets = sorted(p.parent for p in item.rglob(TILESET_NAME) if p.is_file() and not hidden(p))
            tops = [d for d in tilesets if not any(d != o and d.is_relative_to(o) for o in tilesets)]
            found = sorted([d / TILESET_NAME for d in tops] + [
                p for p in item.rglob("*") if p.is_file() and not hidden(p)
                and (p.suffix.lower() in MESH_EXTENSIONS or p.name.lower().endswith((".city.json", ".cityjson")))
                and not any(p.is_relative_to(d) for d in tops)])
            if not found:
                raise InputError(item, f"folder holds no mesh files ({', '.join(MESH_EXTENSIONS)}, tileset.json, "
                                       ".city.json)")
            out.extend(found)
        else:
            out.append(item)
    return out


def load_scene(paths: PathLike | Iterable[PathLike], origin=None, crs: str | None = None,
               shift_from_crs: bool = False, max_error: float | None = None, root: PathLike | None = None,
               allow_outside_paths: bool = False) -> MeshScene:
    """Load mesh files / tile folders / tilesets / CityJSON files as one local-frame scene.

    ``origin`` (float64, CRS units) is the scene origin: ``crs_xyz = local_xyz + origin``.
    Files in CRS coordinates (``shift_from_crs``, CityJSON, earth-centred tilesets, or
    detected, see module doc) have it subtracted in float64; when it is not given, it is the
    file's declared origin, or for CRS-coordinate files the rounded centre of their bounding
    box (z = 0, so local z stays the height), else zero. ``crs`` defaults to the one a file
    declares. ``max_error`` picks a tileset's level of detail. ``root``: the folder that every
    mesh file and every file they name (textures, URIs, tiles) must resolve inside, unless
    ``allow_outside_paths`` (see module doc).
    """
    paths = mesh_files(paths)
    if root is not None and not allow_outside_paths:  # a tile folder may hold links leading out
        for p in paths:
            resolve_inside(root, p.relative_to(root) if p.is_relative_to(root) else p, "mesh file",
                           source=p)
    opts = {"crs": crs, "max_error": max_error, "root": None if root is None else Path(root),
            "allow_outside": allow_outside_paths}
    files = [_load_file(p, opts) for p in paths]
    req_origin = None if origin is None else origin_array(origin)
    shifted = [f.origin is None and (f.in_crs or shift_from_crs or _looks_like_crs(f)) for f in files]

    if req_origin is not None:
        scene_origin = req_origin
    elif any(f.origin is not None for f in files):
        scene_origin = next(f.origin for f in files if f.origin is not None)
    elif any(shifted):
        scene_origin = _auto_origin([f for f, s in zip(files, shifted) if s])
    else:
        scene_origin = np.zeros(3)

    declared = {f.crs for f in files if f.crs}
    if crs is None and len(declared) > 1:
        raise InputError(None, f"mesh files declare different CRSs: {sorted(declared)}")
    for f in files:
        if crs is not None and f.crs and not same_horizontal_crs(f.crs, crs):
            raise InputError(f.path, f"file declares CRS {f.crs!r} but {crs!r} was requested")
    scene_crs = crs if crs is not None else next(iter(declared), None)
    label_names: dict[int, str] = {}
    for f in files:  # a file's own table (CityJSON) or the default one; later files win
        label_names.update(f.label_names or SEMANTIC_LABELS)

    parts: list[MeshPart] = []
    for f, shift in zip(files, shifted):
        if f.origin is not None:
            delta = f.origin - scene_origin  # re-base local coordinates, exactly in float64
        elif shift:
            delta = -scene_origin
        else:
            delta = np.zeros(3)
        for rp in f.parts:
            v = rp.vertices + delta if np.any(delta) else rp.vertices
            parts.append(MeshPart(name=rp.name, vertices=v.astype(np.float32), faces=rp.faces, uv=rp.uv,
                                  texture=rp.texture, colors=rp.colors, face_colors=rp.face_colors,
                                  face_labels=rp.face_labels))
    return MeshScene(parts=parts, origin=scene_origin, crs=scene_crs, label_names=label_names,
                     source=[str(f.path) for f in files])


def load_dataset_scene(dataset_dir: PathLike, allow_outside_paths: bool = False) -> MeshScene:
    """The map of a DATASET.md folder: ``mesh`` files (local coordinates), ``crs``, ``origin``;
    every file confined to the folder unless ``allow_outside_paths``."""
    from meshloc.geometry.geo import GeoFrame

    dataset_dir = Path(dataset_dir)
    jpath = dataset_dir / "dataset.json"
    if not jpath.is_file():
        raise InputError(jpath, "file not found (a dataset folder needs dataset.json)")
    try:
        d = json.loads(jpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(jpath, f"not valid JSON: {one_line(e)}") from None
    frame = GeoFrame.from_dataset_json(d, path=jpath)
    mesh = d.get("mesh")
    if isinstance(mesh, str):
        mesh = [mesh]
    if not mesh or not all(isinstance(m, str) for m in mesh):
        raise InputError(jpath, "'mesh' must name one or more mesh files relative to the folder")
    files = [resolve_inside(dataset_dir, m, "mesh file", allow_outside_paths, source=jpath) for m in mesh]
    return load_scene(files, origin=frame.origin, crs=frame.crs, root=dataset_dir,
                      allow_outside_paths=allow_outside_paths)


def save_scene(scene: MeshScene, path: PathLike) -> None:
    """Write a scene to ``.ply`` (one binary PLY: colours, face ``label``, one texture) or ``.glb``.

    Both record the scene's origin and CRS, so :func:`load_scene` gives the same scene back.
    PLY holds a single texture, so a textured scene must have exactly one part there.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".ply":
        ply.save_ply(scene, path)
    elif ext == ".glb":
        gltf.save_glb(scene, path)
    else:
        raise InputError(path, f"cannot save a mesh as '{ext or path.name}' (use .ply or .glb)")


# ---------------------------------------------------------------------------- loading
def same_horizontal_crs(a: str, b: str) -> bool:
    """Whether two CRS strings name the same CRS, or a compound CRS and its projected part
    (heights pass through unchanged, see :mod:`meshloc.geometry.geo`)."""
    if a.strip().upper() == b.strip().upper():
        return True
    import pyproj
    from pyproj.exceptions import CRSError

    def horizontal(c: str):
        crs = pyproj.CRS.from_user_input(c)
        return next((s for s in crs.sub_crs_list if s.is_projected), crs) if crs.is_compound else crs

    try:
        return horizontal(a).equals(horizontal(b), ignore_axis_order=True)
    except CRSError:
        return False


def _looks_like_crs(f: RawFile) -> bool:
    return any(len(p.vertices) and np.abs(p.vertices).max() > CRS_COORD_THRESHOLD for p in f.parts)


def _auto_origin(files: list[RawFile]) -> np.ndarray:
    v = np.concatenate([p.vertices for f in files for p in f.parts])
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2
    origin = np.round(centre / 100.0) * 100.0  # a round number users can read and retype
    if np.abs(v[:, 2]).max() <= CRS_COORD_THRESHOLD:
        origin[2] = 0.0  # keep heights as they are: local z == CRS z
    return origin


def _load_file(path: Path, opts: dict) -> RawFile:
    """One file through trimesh (or the tileset / CityJSON reader), with the checks and extras of its
    format; the files it names must resolve inside ``opts["root"]`` (default: its folder) unless
    ``opts["allow_outside"]``."""
    root, allow_outside = opts["root"], opts["allow_outside"]
    if not path.exists():
        raise InputError(path, "file not found")
    if not path.is_file():
        raise InputError(path, "not a file")
    fmt = mesh_format(path)
    if fmt == "3dtiles":
        return tiles3d.load_tileset(path, crs=opts["crs"], max_error=opts["max_error"], root=opts["root"],
                                    allow_outside=opts["allow_outside"])
    if fmt == "cityjson":
        return cityjson.read_cityjson(path)
    ext = path.suffix.lower()
    load_kwargs: dict = {}
    declared_origin, declared_crs, header, parsed = None, None, None, None
    if ext == ".ply":
        header = ply.read_ply_header(path)
        declared_origin, declared_crs = header.origin, header.crs
        if header.texture_file is not None:
            tex = resolve_inside(path.parent if root is None else root, header.texture_file, "TextureFile",
                                 allow_outside, source=path, base=path.parent)
            check_image_file(tex, path, "TextureFile")
        # per-vertex UVs need no seam splitting; keeping trimesh from re-indexing keeps order
        if header.vertex_uv and not header.face_texcoord:
            load_kwargs["fix_texture"] = False
    elif ext == ".obj":
        obj_textures = obj.check_obj_materials(path, root, allow_outside)
    else:
        parsed = gltf.gltf_json(path)  # read once: the checks here and the feature classes below
        gltf.check_gltf_images(path, root, allow_outside, parsed)

    import trimesh

    try:
        tscene = trimesh.load_scene(str(path), file_type=ext[1:], process=False, **load_kwargs)
    except Exception as e:  # trimesh raises many kinds for bad files
        raise InputError(path, f"cannot read {ext[1:].upper()} file: {one_line(e)}") from None

    declared, classes = None, {}
    if ext in (".glb", ".gltf"):
        declared_origin, declared_crs = gltf.declared_frame(tscene)
        declared = gltf.declared_labels(tscene)  # the meshloc writer's own label table and nodes
        if declared is None:  # another writer's: EXT_mesh_features classes, else label words in names
            classes = feature_classes.metadata_classes(*parsed, path)

    parts: list[RawPart] = []
    multi = len(tscene.graph.nodes_geometry) > 1
    for node in tscene.graph.nodes_geometry:
        T, gname = tscene.graph[node]
        geom = tscene.geometry[gname]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        name = f"{path.stem}/{node}" if multi else path.stem
        if ext == ".ply":
            tex_name = header.texture_file
        elif ext == ".obj":
            tex = obj_textures.get(getattr(getattr(geom.visual, "material", None), "name", None))
            tex_name = tex.name if tex is not None else None
        else:
            tex_name = None
        part = raw_part(geom, np.asarray(T, np.float64), name, path, tex_name)
        if ext == ".obj":
            obj.fill_obj_texture(part, geom, obj_textures)
        elif ext == ".ply":
            ply.fill_ply_extras(part, geom, header, path)
        else:
            part.face_labels = feature_classes.face_labels(geom, classes)
            label = declared[1].get(node) if declared else gltf.label_from_names(node, gname)
            if label is not None and part.face_labels is None:
                part.face_labels = np.full(len(part.faces), label, np.int32)
        parts.append(part)
    if not parts:
        raise InputError(path, "mesh has no faces")
    names = declared[0] if declared else (tiles3d.TILESET_LABELS if classes else None)
    return RawFile(path, parts, declared_origin, declared_crs, label_names=names)
