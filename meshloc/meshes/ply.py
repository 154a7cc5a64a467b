"""PLY: the header fields trimesh does not keep, per-polygon labels, and the binary writer.

Reading is trimesh's; this module adds what meshloc files carry beyond it: the
``comment meshloc_origin`` / ``comment meshloc_crs`` lines, a ``comment TextureFile`` image
(checked before trimesh silently drops a bad one), and a face property ``label`` or
``semantic`` expanded onto the triangles trimesh makes of polygons. The writer stores one
binary PLY: vertex colours or face colours, face ``label``, at most one texture.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.scene import MeshScene
from meshloc.meshes.raw import RawPart, attach_texture, one_line, origin_array, unmerge_face_colors
from meshloc.util.files import atomic_path

LABEL_PROPERTIES = ("label", "semantic")
_TEXCOORDS = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"))


@dataclass
class PlyHeader:
    texture_file: str | None
    origin: np.ndarray | None
    crs: str | None
    label_property: str | None
    vertex_uv: bool
    face_texcoord: bool


def read_ply_header(path: Path) -> PlyHeader:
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
                    origin = origin_array([float(x) for x in tok[2:5]])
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
    vertex_uv = any(a in vprops and b in vprops for a, b in _TEXCOORDS)
    return PlyHeader(texture, origin, crs, label, vertex_uv, "texcoord" in fprops)


def _polygon_sizes(index_data) -> np.ndarray:
    arr = np.asarray(index_data, dtype=object) if not isinstance(index_data, np.ndarray) else index_data
    if arr.dtype != object and arr.ndim == 2:
        return np.full(len(arr), arr.shape[1])
    return np.array([len(x) for x in arr])


def triangle_polygons(sizes: np.ndarray) -> np.ndarray:
    """(T,) the polygon each of trimesh's triangles comes from, for polygons of ``sizes`` corners.

    Triangulating polygons made of their own index with trimesh's function gives the order
    trimesh loads them in (triangles first, quads in two blocks, fans of larger polygons).
    """
    from trimesh.geometry import triangulate_quads

    sizes = np.asarray(sizes, np.int64)
    if np.all(sizes == 3):
        return np.arange(len(sizes))
    own = np.repeat(np.arange(len(sizes)), sizes)
    if np.all(sizes == sizes[0]):  # trimesh gets one 2D array then, not a ragged list
        polygons = own.reshape(len(sizes), -1)
    else:
        polygons = np.split(own, np.cumsum(sizes)[:-1])
    return triangulate_quads(polygons)[:, 0]


def fill_ply_extras(part: RawPart, geom, ply: PlyHeader, path: Path) -> None:
    """The TextureFile image trimesh did not attach, and per-triangle labels."""
    if ply.texture_file is not None and part.texture is None:
        if not attach_texture(part, geom, path.parent / ply.texture_file):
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
        sizes = _polygon_sizes(idx)
    except Exception as e:
        raise InputError(path, f"cannot read face property '{ply.label_property}': {one_line(e)}") from None
    # a label count that does not match the polygons is reported by the check below
    tri = labels if len(labels) != len(sizes) else labels[triangle_polygons(sizes)]
    if len(tri) != len(part.faces):
        raise InputError(path, f"face property '{ply.label_property}' has {len(tri)} values for {len(part.faces)} triangles")
    part.face_labels = tri.astype(np.int32)


def _names(raw) -> tuple:
    if isinstance(raw, dict):
        return tuple(raw)
    return tuple(raw.dtype.names or ())


def save_ply(scene: MeshScene, path: Path) -> None:
    """One binary PLY (see :func:`meshloc.meshes.io.save_scene`)."""
    from PIL import Image

    textured = [p for p in scene.parts if p.texture is not None]
    if textured and len(scene.parts) > 1:
        raise InputError(path, f"PLY holds one texture but the scene has {len(scene.parts)} parts; save as .glb")
    parts = scene.parts
    # one appearance source per file: vertex colours, unless every coloured part has face colours
    if any(p.colors is not None for p in parts):
        parts = [unmerge_face_colors(p) if p.face_colors is not None else p for p in parts]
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
