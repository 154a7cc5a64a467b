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

Every problem with an input file raises :class:`~meshloc.errors.InputError` naming it.
"""

from __future__ import annotations

import io
import json
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from meshloc.errors import InputError
from meshloc.util.files import atomic_path
from meshloc.geometry.scene import SEMANTIC_LABELS, MeshPart, MeshScene

MESH_EXTENSIONS = (".ply", ".obj", ".glb", ".gltf")
CRS_COORD_THRESHOLD = 1e5  # |coordinate| above this (metres) means "CRS coordinates, not local"
LABEL_PROPERTIES = ("label", "semantic")
NAME_LABELS = ("floor", "ceiling", "wall", "door", "window", "opening")
# a label word not inside another word: "Wall_01", "SM_floor", "WallNorth", "roomCeiling", "doors",
# "FloorPlan" match; "wallpaper", "indoor", "floorplan" do not
_NAME_LABEL_RE = re.compile(
    r"(?:(?<![A-Za-z])(?i:(" + "|".join(NAME_LABELS) + r"))|(" + "|".join(w.capitalize() for w in NAME_LABELS)
    + r"))s?(?![a-z])")
_PLY_TEXCOORDS = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"))

PathLike = str | Path


@dataclass
class _RawPart:
    """A part before the shift to the local frame (float64 vertices, node transform applied)."""

    name: str
    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray
    uv: np.ndarray | None = None
    texture: np.ndarray | None = None
    colors: np.ndarray | None = None
    face_colors: np.ndarray | None = None
    face_labels: np.ndarray | None = None


@dataclass
class _RawFile:
    path: Path
    parts: list[_RawPart]
    origin: np.ndarray | None = None  # declared by the file (meshloc writer)
    crs: str | None = None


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
               shift_from_crs: bool = False) -> MeshScene:
    """Load mesh files / tile folders as one local-frame scene.

    ``origin`` (float64, CRS units) is the scene origin: ``crs_xyz = local_xyz + origin``.
    Files in CRS coordinates (``shift_from_crs`` or detected, see module doc) have it
    subtracted in float64; when it is not given, it is the file's declared origin, or for
    CRS-coordinate files the rounded centre of their bounding box (z = 0, so local z stays
    the height), else zero. ``crs`` defaults to the one a file declares.
    """
    files = [_load_file(p) for p in mesh_files(paths)]
    req_origin = None if origin is None else _origin_array(origin)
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


def load_dataset_scene(dataset_dir: PathLike) -> MeshScene:
    """The map of a DATASET.md folder: ``mesh`` files (local coordinates), ``crs``, ``origin``."""
    from meshloc.geometry.geo import GeoFrame

    dataset_dir = Path(dataset_dir)
    jpath = dataset_dir / "dataset.json"
    if not jpath.is_file():
        raise InputError(jpath, "file not found (a dataset folder needs dataset.json)")
    try:
        d = json.loads(jpath.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(jpath, f"not valid JSON: {_one_line(e)}") from None
    frame = GeoFrame.from_dataset_json(d, path=jpath)
    mesh = d.get("mesh")
    if isinstance(mesh, str):
        mesh = [mesh]
    if not mesh or not all(isinstance(m, str) for m in mesh):
        raise InputError(jpath, "'mesh' must name one or more mesh files relative to the folder")
    return load_scene([dataset_dir / m for m in mesh], origin=frame.origin, crs=frame.crs)


def save_scene(scene: MeshScene, path: PathLike) -> None:
    """Write a scene to ``.ply`` (one binary PLY: colours, face ``label``, one texture) or ``.glb``.

    Both record the scene's origin and CRS, so :func:`load_scene` gives the same scene back.
    PLY holds a single texture, so a textured scene must have exactly one part there.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".ply":
        _save_ply(scene, path)
    elif ext == ".glb":
        _save_glb(scene, path)
    else:
        raise InputError(path, f"cannot save a mesh as '{ext or path.name}' (use .ply or .glb)")


# ---------------------------------------------------------------------------- loading
def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    msg = text[0] if text else type(e).__name__
    return msg if len(msg) <= 200 else msg[:197] + "..."


def _origin_array(origin) -> np.ndarray:
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise InputError(None, f"origin must be 3 finite numbers, got {np.asarray(origin).tolist()}")
    return o


def _looks_like_crs(f: _RawFile) -> bool:
    return any(len(p.vertices) and np.abs(p.vertices).max() > CRS_COORD_THRESHOLD for p in f.parts)


def _auto_origin(files: list[_RawFile]) -> np.ndarray:
    v = np.concatenate([p.vertices for f in files for p in f.parts])
    lo, hi = v.min(0), v.max(0)
    centre = (lo + hi) / 2
    origin = np.round(centre / 100.0) * 100.0  # a round number users can read and retype
    if np.abs(v[:, 2]).max() <= CRS_COORD_THRESHOLD:
        origin[2] = 0.0  # keep heights as they are: local z == CRS z
    return origin


def _load_file(path: Path) -> _RawFile:
    if not path.exists():
        raise InputError(path, "file not found")
    if not path.is_file():
        raise InputError(path, "not a file")
    ext = path.suffix.lower()
    if ext not in MESH_EXTENSIONS:
        raise InputError(path, f"unknown mesh format '{path.suffix or path.name}' (expected {', '.join(MESH_EXTENSIONS)})")
    load_kwargs: dict = {}
    declared_origin, declared_crs, ply = None, None, None
    if ext == ".ply":
        ply = _read_ply_header(path)
        declared_origin, declared_crs = ply.origin, ply.crs
        if ply.texture_file is not None:
            _check_image_file(path.parent / ply.texture_file, path, "TextureFile")
        # per-vertex UVs need no seam splitting; keeping trimesh from re-indexing keeps order
        if ply.vertex_uv and not ply.face_texcoord:
            load_kwargs["fix_texture"] = False
    elif ext == ".obj":
        obj_textures = _check_obj_materials(path)
    else:
        _check_gltf_images(path)

    import trimesh

    try:
        tscene = trimesh.load_scene(str(path), file_type=ext[1:], process=False, **load_kwargs)
    except Exception as e:  # trimesh raises many kinds for bad files
        raise InputError(path, f"cannot read {ext[1:].upper()} file: {_one_line(e)}") from None

    if ext in (".glb", ".gltf"):
        meta = (tscene.metadata or {}).get("meshloc") or {}
        if "origin" in meta:
            declared_origin = _origin_array(meta["origin"])
        declared_crs = meta.get("crs") or None

    parts: list[_RawPart] = []
    multi = len(tscene.graph.nodes_geometry) > 1
    for node in tscene.graph.nodes_geometry:
        T, gname = tscene.graph[node]
        geom = tscene.geometry[gname]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        name = f"{path.stem}/{node}" if multi else path.stem
        if ext == ".ply":
            tex_name = ply.texture_file
        elif ext == ".obj":
            tex = obj_textures.get(getattr(getattr(geom.visual, "material", None), "name", None))
            tex_name = tex.name if tex is not None else None
        else:
            tex_name = None
        part = _raw_part(geom, np.asarray(T, np.float64), name, path, tex_name)
        if ext == ".obj":
            _fill_obj_texture(part, geom, obj_textures, path)
        elif ext == ".ply":
            _fill_ply_extras(part, geom, ply, path)
        else:
            label = _label_from_names(node, gname)
            if label is not None:
                part.face_labels = np.full(len(part.faces), label, np.int32)
        parts.append(part)
    if not parts:
        raise InputError(path, "mesh has no faces")
    return _RawFile(path, parts, declared_origin, declared_crs)


def _raw_part(geom, T: np.ndarray, name: str, path: Path, texture_name: str | None = None) -> _RawPart:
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
    part = _RawPart(name=name, vertices=v, faces=faces.astype(np.int32))
    vis = geom.visual
    kind = getattr(vis, "kind", None)
    if kind == "texture":
        mat = vis.material
        image = getattr(mat, "baseColorTexture", None) if hasattr(mat, "baseColorTexture") else getattr(mat, "image", None)
        uv = vis.uv
        if image is not None and uv is not None and len(uv) == len(v):
            part.uv = np.asarray(uv, np.float32)
            part.texture = _image_to_rgb(image, path, name, texture_name)
        else:
            part.colors = np.tile(np.asarray(mat.main_color, np.uint8)[:3], (len(v), 1))
    elif kind == "vertex":
        part.colors = np.asarray(vis.vertex_colors, np.uint8)[:, :3].copy()
    elif kind == "face":
        part.face_colors = np.asarray(vis.face_colors, np.uint8)[:, :3].copy()
    elif kind is None and hasattr(vis, "material"):  # textured visual with neither uv nor image
        part.colors = np.tile(np.asarray(vis.material.main_color, np.uint8)[:3], (len(v), 1))
    return part


def _image_to_rgb(image, path: Path, what: str, texture_name: str | None = None) -> np.ndarray:
    try:
        return np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))
    except Exception as e:  # decoding is lazy in PIL: truncated/corrupt data fails here
        name = f"texture '{texture_name}'" if texture_name else "texture"
        raise InputError(path, f"{name} of '{what}' cannot be decoded: {_one_line(e)}") from None


def _check_image_file(img: Path, owner: Path, what: str) -> None:
    if not img.is_file():
        raise InputError(owner, f"{what} '{img.name}' not found ({img})")
    _check_image_bytes(img.read_bytes(), owner, f"{what} '{img.name}'")


def _check_image_bytes(blob: bytes, owner: Path, what: str) -> None:
    """Header and (PNG) chunk checks only: full decoding happens once, in :func:`_image_to_rgb`,
    which reports truncated data."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(blob)) as im:
            im.verify()
    except Exception as e:
        raise InputError(owner, f"{what} is not a readable image: {_one_line(e)}") from None


def _label_from_names(*names: str) -> int | None:
    ids = {v: k for k, v in SEMANTIC_LABELS.items()}
    for n in names:
        m = _NAME_LABEL_RE.search(str(n))
        if m:
            return ids[(m.group(1) or m.group(2)).lower()]
    return None


# -- PLY
@dataclass
class _PlyHeader:
    texture_file: str | None
    origin: np.ndarray | None
    crs: str | None
    label_property: str | None
    vertex_uv: bool
    face_texcoord: bool


def _read_ply_header(path: Path) -> _PlyHeader:
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(path, "not a PLY file (no 'ply' magic or 'end_header')")
    lines = head[:end].decode("latin-1").splitlines()
    texture, origin, crs, label = None, None, None, None
    element, vprops, fprops = None, set(), []
    for lineno, raw in enumerate(lines, 1):
        tok = raw.split()
        if not tok:
            continue
        if tok[0] == "comment" and len(tok) > 1:
            key = tok[1].lower()
            if key == "texturefile":
                texture = raw.split(None, 2)[2].strip() if len(tok) > 2 else None
            elif key == "meshloc_origin":
                try:
                    origin = _origin_array([float(x) for x in tok[2:5]])
                except (ValueError, InputError):
                    raise InputError(path, "bad 'comment meshloc_origin' (expected 3 numbers)", line=lineno) from None
            elif key == "meshloc_crs" and len(tok) > 2:
                crs = raw.split(None, 2)[2].strip()
        elif tok[0] == "element" and len(tok) >= 2:
            element = tok[1]
        elif tok[0] == "property" and element == "vertex":
            vprops.add(tok[-1])
        elif tok[0] == "property" and element == "face":
            fprops.append(tok[-1])
    label = next((p for p in LABEL_PROPERTIES if p in fprops), None)
    vertex_uv = any(a in vprops and b in vprops for a, b in _PLY_TEXCOORDS)
    return _PlyHeader(texture, origin, crs, label, vertex_uv, "texcoord" in fprops)


def _ply_polygon_sizes(index_data) -> np.ndarray:
    arr = np.asarray(index_data, dtype=object) if not isinstance(index_data, np.ndarray) else index_data
    if arr.dtype != object and arr.ndim == 2:
        return np.full(len(arr), arr.shape[1])
    return np.array([len(x) for x in arr])


def _fill_ply_extras(part: _RawPart, geom, ply: _PlyHeader, path: Path) -> None:
    if ply.texture_file is not None and part.texture is None:
        if not _attach_texture(part, geom, path.parent / ply.texture_file):
            raise InputError(path, f"TextureFile '{ply.texture_file}' is given but the vertices have no texture coordinates")
    if ply.label_property is None:
        return
    raw = (geom.metadata or {}).get("_ply_raw", {}).get("face", {}).get("data")
    try:
        labels = np.asarray(raw[ply.label_property]).astype(np.int64).reshape(-1)
        index_name = next(n for n in ("vertex_indices", "vertex_index") if n in _names(raw))
        idx = raw[index_name]
        if isinstance(idx, np.ndarray) and idx.dtype.names and "f1" in idx.dtype.names:
            idx = idx["f1"]
        sizes = _ply_polygon_sizes(idx)
    except Exception as e:
        raise InputError(path, f"cannot read face property '{ply.label_property}': {_one_line(e)}") from None
    # trimesh triangulates triangles first, then quads (two blocks), then fans of larger polygons
    if np.all(sizes == 3):
        tri = labels
    else:
        tri = np.concatenate([labels[sizes == 3], labels[sizes == 4], labels[sizes == 4],
                              np.repeat(labels[sizes > 4], sizes[sizes > 4] - 2)])
    if len(tri) != len(part.faces):
        raise InputError(path, f"face property '{ply.label_property}' has {len(tri)} values for {len(part.faces)} triangles")
    part.face_labels = tri.astype(np.int32)


def _names(raw) -> tuple:
    if isinstance(raw, dict):
        return tuple(raw)
    return tuple(raw.dtype.names or ())


# -- OBJ
_MTL_OPTION_ARGS = {"-blendu": 1, "-blendv": 1, "-cc": 1, "-clamp": 1, "-bm": 1, "-boost": 1, "-mm": 2,
                    "-o": 3, "-s": 3, "-t": 3, "-texres": 1, "-imfchan": 1, "-type": 1}


def _mtl_map_file(args: str) -> str:
    """The file name of a ``map_Kd [options] file`` statement (options may precede it)."""
    tok = args.split()
    i = 0
    while i < len(tok) and tok[i].startswith("-") and tok[i].lower() in _MTL_OPTION_ARGS:
        n = _MTL_OPTION_ARGS[tok[i].lower()]
        i += 1
        taken = 0
        while i < len(tok) - 1 and taken < n and re.fullmatch(r"[-+]?[\d.eE+-]+|on|off", tok[i]):
            i += 1
            taken += 1
    return " ".join(tok[i:]).replace("\\", "/")


def _check_obj_materials(path: Path) -> dict[str, Path]:
    """Check every mtllib and map_Kd an OBJ names; return {material name: texture path}."""
    textures: dict[str, Path] = {}
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise InputError(path, f"cannot read: {_one_line(e)}") from None
    libs = [ln.split(None, 1)[1].strip() for ln in text.splitlines()
            if ln.startswith("mtllib") and len(ln.split(None, 1)) == 2]
    for lib in libs:
        mtl = path.parent / lib.replace("\\", "/")
        if not mtl.is_file():
            raise InputError(path, f"material library '{lib}' not found ({mtl})")
        current = None
        for lineno, ln in enumerate(mtl.read_text(errors="replace").splitlines(), 1):
            s = ln.strip()
            key = s.split(None, 1)[0].lower() if s else ""
            if key == "newmtl":
                current = s.split(None, 1)[1].strip() if len(s.split(None, 1)) == 2 else ""
            elif key == "map_kd":
                name = _mtl_map_file(s.split(None, 1)[1] if len(s.split(None, 1)) == 2 else "")
                img = mtl.parent / name
                if not name or not img.is_file():
                    raise InputError(mtl, f"map_Kd texture '{name}' not found ({img})", line=lineno)
                _check_image_file(img, mtl, "map_Kd texture")
                if current is not None:
                    textures[current] = img
    return textures


def _fill_obj_texture(part: _RawPart, geom, textures: dict[str, Path], path: Path) -> None:
    """trimesh silently skips a map_Kd it cannot parse (options before the name): load it here."""
    mat = getattr(geom.visual, "material", None)
    img_path = textures.get(getattr(mat, "name", None)) if mat is not None else None
    if part.texture is None and img_path is not None:
        _attach_texture(part, geom, img_path)  # without UVs the material colour stays


def _attach_texture(part: _RawPart, geom, img_path: Path) -> bool:
    """Load a texture trimesh did not attach; False when the mesh has no usable UVs."""
    from PIL import Image

    uv = getattr(geom.visual, "uv", None)
    if uv is None or len(uv) != len(part.vertices):
        return False
    with Image.open(img_path) as im:
        part.texture = _image_to_rgb(im, img_path, part.name, img_path.name)
    part.uv = np.asarray(uv, np.float32)
    part.colors = None
    return True


# -- GLTF / GLB
def _gltf_json(path: Path) -> tuple[dict, bytes | None]:
    data = path.read_bytes()
    if path.suffix.lower() == ".gltf":
        try:
            return json.loads(data), None
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(path, f"cannot read GLTF file: {_one_line(e)}") from None
    if len(data) < 20 or data[:4] != b"glTF":
        raise InputError(path, "cannot read GLB file: no 'glTF' magic")
    js, binary, off = None, None, 12
    while off + 8 <= len(data):
        n, kind = struct.unpack_from("<I4s", data, off)
        chunk = data[off + 8: off + 8 + n]
        if len(chunk) < n:
            raise InputError(path, "cannot read GLB file: truncated chunk")
        if kind == b"JSON":
            try:
                js = json.loads(chunk)
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise InputError(path, f"cannot read GLB file: {_one_line(e)}") from None
        elif kind == b"BIN\x00":
            binary = chunk
        off += 8 + ((n + 3) & ~3)
    if js is None:
        raise InputError(path, "cannot read GLB file: no JSON chunk")
    return js, binary


def _check_gltf_images(path: Path) -> None:
    """Check that every image the file holds or names exists and is an image (trimesh drops bad ones)."""
    js, binary = _gltf_json(path)
    images = js.get("images") or []
    for i, img in enumerate(images):
        what = f"image {i} ('{img.get('name') or img.get('uri', '')[:40]}')"
        if img.get("mimeType") == "image/ktx2":
            raise InputError(path, f"{what} is KTX2, which cannot be decoded here; convert textures to PNG/JPEG")
        if "bufferView" in img:
            try:
                view = js["bufferViews"][img["bufferView"]]
                buf = js["buffers"][view["buffer"]]
                if "uri" in buf:
                    raw = _gltf_uri_bytes(buf["uri"], path, f"buffer {view['buffer']}")
                elif binary is not None:
                    raw = binary
                else:
                    raise KeyError("GLB BIN chunk")
                start = view.get("byteOffset", 0)
                blob = raw[start: start + view["byteLength"]]
            except (KeyError, IndexError, TypeError) as e:
                raise InputError(path, f"{what}: bad bufferView ({_one_line(e)})") from None
        elif "uri" in img:
            blob = _gltf_uri_bytes(img["uri"], path, what)
        else:
            raise InputError(path, f"{what} has neither a uri nor a bufferView")
        _check_image_bytes(blob, path, what)


def _gltf_uri_bytes(uri: str, path: Path, what: str) -> bytes:
    import base64
    from urllib.parse import unquote

    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except Exception as e:
            raise InputError(path, f"{what}: bad data URI ({_one_line(e)})") from None
    f = path.parent / unquote(uri)
    if not f.is_file():
        raise InputError(path, f"{what}: file '{uri}' not found ({f})")
    return f.read_bytes()


# ---------------------------------------------------------------------------- saving
def _unmerge_face_colors(part: MeshPart) -> MeshPart:
    """Give every face its own three vertices so face colours become vertex colours."""
    flat = part.faces.reshape(-1)
    return MeshPart(part.name, part.vertices[flat], np.arange(len(flat)).reshape(-1, 3),
                    colors=np.repeat(part.face_colors, 3, axis=0), face_labels=part.face_labels)


def _save_ply(scene: MeshScene, path: Path) -> None:
    from PIL import Image

    textured = [p for p in scene.parts if p.texture is not None]
    if textured and len(scene.parts) > 1:
        raise InputError(path, f"PLY holds one texture but the scene has {len(scene.parts)} parts; save as .glb")
    parts = scene.parts
    # one appearance source per file: vertex colours, unless every coloured part has face colours
    if any(p.colors is not None for p in parts):
        parts = [_unmerge_face_colors(p) if p.face_colors is not None else p for p in parts]
    any_colors = any(p.colors is not None for p in parts)
    any_fcolors = any(p.face_colors is not None for p in parts)
    verts = np.concatenate([p.vertices for p in parts])
    bases = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    faces = np.concatenate([p.faces + b for p, b in zip(parts, bases)])

    vdt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if textured:
        vdt += [("s", "<f4"), ("t", "<f4")]
    if any_colors:
        vdt += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    fdt = [("n", "u1"), ("v", "<i4", (3,))]
    if any_fcolors:
        fdt += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if scene.has_labels:
        fdt += [("label", "<i4")]

    vrec = np.zeros(len(verts), dtype=vdt)
    vrec["x"], vrec["y"], vrec["z"] = verts.T
    if textured:
        vrec["s"], vrec["t"] = textured[0].uv.T
    if any_colors:
        vrec["red"], vrec["green"], vrec["blue"] = np.concatenate([p.vertex_rgb() for p in parts]).T
    frec = np.zeros(len(faces), dtype=fdt)
    frec["n"], frec["v"] = 3, faces
    if any_fcolors:
        fc = np.concatenate([p.face_colors if p.face_colors is not None else np.full((p.n_faces, 3), 180, np.uint8)
                             for p in parts])
        frec["red"], frec["green"], frec["blue"] = fc.T
    if scene.has_labels:
        frec["label"] = scene.face_labels  # face order is unchanged by the unmerging above

    header = ["ply", "format binary_little_endian 1.0",
              "comment meshloc scene, local frame: crs_xyz = local_xyz + origin",
              "comment meshloc_origin " + " ".join(repr(float(x)) for x in scene.origin)]
    if scene.crs:
        header.append(f"comment meshloc_crs {scene.crs}")
    if textured:
        tex_name = f"{path.stem}_texture.png"
        header.append(f"comment TextureFile {tex_name}")
        with atomic_path(path.parent / tex_name) as tmp:
            Image.fromarray(textured[0].texture).save(tmp, format="PNG")
    header.append(f"element vertex {len(verts)}")
    header += [f"property {'float' if t == '<f4' else 'uchar'} {n}" for n, t in vdt]
    header.append(f"element face {len(faces)}")
    header.append("property list uchar int vertex_indices")
    header += [f"property {'int' if d[1] == '<i4' else 'uchar'} {d[0]}" for d in fdt[2:]]
    header.append("end_header")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vrec.tobytes())
        f.write(frec.tobytes())


def _save_glb(scene: MeshScene, path: Path) -> None:
    import trimesh
    from PIL import Image
    from trimesh.visual import ColorVisuals, TextureVisuals
    from trimesh.visual.material import PBRMaterial

    out = trimesh.Scene()
    used: set[str] = set()
    for part in scene.parts:
        # GLB has no per-face attributes: one node per label, named after it (read back by name)
        labels = part.face_labels if part.face_labels is not None else np.full(part.n_faces, -1, np.int32)
        for lab in np.unique(labels):
            sel = np.flatnonzero(labels == lab)
            name = scene.label_names.get(int(lab), f"label{int(lab)}") if lab >= 0 else _unlabelled_name(part.name)
            node = name
            k = 1
            while node in used:
                node, k = f"{name}_{k}", k + 1
            used.add(node)
            sub = MeshPart(part.name, part.vertices, part.faces[sel], uv=part.uv, texture=part.texture,
                           colors=part.colors,
                           face_colors=None if part.face_colors is None else part.face_colors[sel])
            if sub.face_colors is not None:  # glTF only has vertex colours
                sub = _unmerge_face_colors(sub)
            keep, inv = np.unique(sub.faces, return_inverse=True)  # drop vertices of other labels
            mesh = trimesh.Trimesh(vertices=sub.vertices[keep], faces=inv.reshape(-1, 3), process=False)
            if sub.texture is not None:
                mat = PBRMaterial(baseColorTexture=Image.fromarray(sub.texture), baseColorFactor=[255, 255, 255, 255],
                                  metallicFactor=0.0, roughnessFactor=1.0)
                mesh.visual = TextureVisuals(uv=sub.uv[keep], material=mat)
            elif sub.colors is not None:
                c = sub.colors[keep, :3]
                mesh.visual = ColorVisuals(mesh, vertex_colors=np.column_stack([c, np.full(len(c), 255, np.uint8)]))
            out.add_geometry(mesh, node_name=node, geom_name=node)
    out.metadata["meshloc"] = {"origin": [float(x) for x in scene.origin], "crs": scene.crs}
    with atomic_path(path) as tmp:
        tmp.write_bytes(out.export(file_type="glb"))


def _unlabelled_name(name: str) -> str:
    """A part name that will not be read back as a label."""
    clean = re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "part"
    return _NAME_LABEL_RE.sub(lambda m: m.group(0)[0] + "_" + m.group(0)[1:].lower(), clean)
