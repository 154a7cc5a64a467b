"""Mesh files <-> :class:`~meshloc.geometry.scene.MeshScene`: PLY, OBJ+MTL, GLB/GLTF, folders of tiles.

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

Semantic labels: a PLY face property ``label`` or ``semantic``, or, in GLB/GLTF, a node or
mesh name containing floor / ceiling / wall / door / window / opening ("object" is not
matched: exporters name nodes "Object_3").

This module holds the entry points, the dispatch on the extension and the origin
handling; trimesh reads every format, and what each needs beyond it (checks, extras, the
writers) lives in :mod:`~meshloc.meshes.ply`, :mod:`~meshloc.meshes.obj` and
:mod:`~meshloc.meshes.gltf`, over the records they share in :mod:`~meshloc.meshes.raw`.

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
from meshloc.geometry.scene import MeshPart, MeshScene
from meshloc.meshes import gltf, obj, ply
from meshloc.meshes.raw import RawFile, RawPart, check_image_file, image_to_rgb, one_line, origin_array
from meshloc.util.paths import resolve_inside

MESH_EXTENSIONS = (".ply", ".obj", ".glb", ".gltf")
CRS_COORD_THRESHOLD = 1e5  # |coordinate| above this (metres) means "CRS coordinates, not local"

PathLike = str | Path


# ---------------------------------------------------------------------------- public API
def mesh_files(paths: PathLike | Iterable[PathLike]) -> list[Path]:
    """Expand files and folders (searched recursively, sorted) into the mesh files to load."""
    items = [paths] if isinstance(paths, (str, Path)) else list(paths)
    if not items:
        raise InputError(None, "no mesh files given")
    out: list[Path] = []
    for item in map(Path, items):
        if item.is_dir():
            found = sorted(p for p in item.rglob("*") if p.is_file() and p.suffix.lower() in MESH_EXTENSIONS
                           and not any(part.startswith(".") for part in p.relative_to(item).parts))
            if not found:
                raise InputError(item, f"folder holds no mesh files ({', '.join(MESH_EXTENSIONS)})")
            out.extend(found)
        else:
            out.append(item)
    return out


def load_scene(paths: PathLike | Iterable[PathLike], origin=None, crs: str | None = None,
               shift_from_crs: bool = False, root: PathLike | None = None,
               allow_outside_paths: bool = False) -> MeshScene:
    """Load mesh files / tile folders as one local-frame scene.

    ``origin`` (float64, CRS units) is the scene origin: ``crs_xyz = local_xyz + origin``.
    Files in CRS coordinates (``shift_from_crs`` or detected, see module doc) have it
    subtracted in float64; when it is not given, it is the file's declared origin, or for
    CRS-coordinate files the rounded centre of their bounding box (z = 0, so local z stays
    the height), else zero. ``crs`` defaults to the one a file declares. ``root``: the folder
    that every mesh file and every file they name must resolve inside (see module doc).
    """
    paths = mesh_files(paths)
    if root is not None and not allow_outside_paths:  # a tile folder may hold links leading out
        for p in paths:
            resolve_inside(root, p.relative_to(root) if p.is_relative_to(root) else p, "mesh file",
                           source=p)
    files = [_load_file(p, None if root is None else Path(root), allow_outside_paths) for p in paths]
    req_origin = None if origin is None else origin_array(origin)
    shifted = [f.origin is None and (shift_from_crs or _looks_like_crs(f)) for f in files]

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
        if crs is not None and f.crs and f.crs.upper() != crs.upper():
            raise InputError(f.path, f"file declares CRS {f.crs!r} but {crs!r} was requested")
    scene_crs = crs if crs is not None else next(iter(declared), None)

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
    return MeshScene(parts=parts, origin=scene_origin, crs=scene_crs, source=[str(f.path) for f in files])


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


def _load_file(path: Path, root: Path | None = None, allow_outside: bool = False) -> RawFile:
    """One file through trimesh, with the checks and extras of its format module; the files it
    names must resolve inside ``root`` (default: its folder) unless ``allow_outside``."""
    if not path.exists():
        raise InputError(path, "file not found")
    if not path.is_file():
        raise InputError(path, "not a file")
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(path, f"unknown mesh format '{path.suffix or path.name}' (expected {', '.join(MESH_EXTENSIONS)})")
    load_kwargs: dict = {}
    declared_origin, declared_crs, header = None, None, None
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
        gltf.check_gltf_images(path, root, allow_outside)

    import trimesh

    try:
        tscene = trimesh.load_scene(str(path), file_type=ext[1:], process=False, **load_kwargs)
    except Exception as e:  # trimesh raises many kinds for bad files
        raise InputError(path, f"cannot read {ext[1:].upper()} file: {one_line(e)}") from None

    if ext in (".glb", ".gltf"):
        declared_origin, declared_crs = gltf.declared_frame(tscene)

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
        part = _raw_part(geom, np.asarray(T, np.float64), name, path, tex_name)
        if ext == ".obj":
            obj.fill_obj_texture(part, geom, obj_textures)
        elif ext == ".ply":
            ply.fill_ply_extras(part, geom, header, path)
        else:
            label = gltf.label_from_names(node, gname)
            if label is not None:
                part.face_labels = np.full(len(part.faces), label, np.int32)
        parts.append(part)
    if not parts:
        raise InputError(path, "mesh has no faces")
    return RawFile(path, parts, declared_origin, declared_crs)


def _raw_part(geom, T: np.ndarray, name: str, path: Path, texture_name: str | None = None) -> RawPart:
    """A trimesh geometry under node transform ``T``: checked, in float64, with its appearance."""
    v = np.asarray(geom.vertices, dtype=np.float64)
    faces = np.asarray(geom.faces, dtype=np.int64)
    if not np.allclose(T, np.eye(4)):
        v = v @ T[:3, :3].T + T[:3, 3]
        if np.linalg.det(T[:3, :3]) < 0:
            faces = faces[:, ::-1]  # a mirroring node flips the winding (glTF spec)
    if not np.all(np.isfinite(v)):
        raise InputError(path, f"'{name}' has NaN or infinite vertex coordinates")
    if faces.size and (faces.min() < 0 or faces.max() >= len(v)):
        raise InputError(path, f"'{name}' has face indices outside its {len(v)} vertices")
    part = RawPart(name=name, vertices=v, faces=faces.astype(np.int32))
    vis = geom.visual
    kind = getattr(vis, "kind", None)
    if kind == "texture":
        mat = vis.material
        image = getattr(mat, "baseColorTexture", None) if hasattr(mat, "baseColorTexture") else getattr(mat, "image", None)
        uv = vis.uv
        if image is not None and uv is not None and len(uv) == len(v):
            part.uv = np.asarray(uv, np.float32)
            part.texture = image_to_rgb(image, path, name, texture_name)
        else:
            part.colors = np.tile(np.asarray(mat.main_color, np.uint8)[:3], (len(v), 1))
    elif kind == "vertex":
        part.colors = np.asarray(vis.vertex_colors, np.uint8)[:, :3].copy()
    elif kind == "face":
        part.face_colors = np.asarray(vis.face_colors, np.uint8)[:, :3].copy()
    elif kind is None and hasattr(vis, "material"):  # textured visual with neither uv nor image
        part.colors = np.tile(np.asarray(vis.material.main_color, np.uint8)[:3], (len(v), 1))
    return part
