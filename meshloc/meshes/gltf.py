"""GLB / GLTF: image checks, labels from node names, the origin/CRS extras, and the GLB writer.

Reading is trimesh's; it drops images it cannot decode without a word, so every image a
file holds or names is checked first. GLB has no per-face attributes: semantic labels are
node or mesh names containing floor / ceiling / wall / door / window / opening ("object" is
not matched: exporters name nodes "Object_3"), and the writer puts each label's faces in a
node named after it. The scene origin and CRS travel in the scene extras (``"meshloc"``), and
so do the writer's label table (``"labels"``: id -> name) and each labelled node's id
(``"label_nodes"``), so that any table (the synthetic city's "tree", "facade", ...) reads back
with its own ids and names; files without them use the names above.
"""

from __future__ import annotations

import json
import re
import struct
from pathlib import Path

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.scene import SEMANTIC_LABELS, MeshPart, MeshScene
from meshloc.meshes.raw import check_image_bytes, one_line, origin_array, unmerge_face_colors
from meshloc.util.files import atomic_path
from meshloc.util.paths import resolve_inside

NAME_LABELS = ("floor", "ceiling", "wall", "door", "window", "opening")
# a label word not inside another word: "Wall_01", "SM_floor", "WallNorth", "roomCeiling", "doors",
# "FloorPlan" match; "wallpaper", "indoor", "floorplan" do not
_NAME_LABEL_RE = re.compile(
    r"(?:(?<![A-Za-z])(?i:(" + "|".join(NAME_LABELS) + r"))|(" + "|".join(w.capitalize() for w in NAME_LABELS)
    + r"))s?(?![a-z])")


# ---------------------------------------------------------------------------- reading
# Required glTF extensions that reading handles: trimesh decodes Draco (with DracoPy) and
# integer positions (not normalized ones: refused below); the rest change nothing a renderer
# here draws. 3D Tiles content may also require CESIUM_RTC, which meshloc.meshes.tiles3d applies.
SUPPORTED_REQUIRED = ("KHR_draco_mesh_compression", "KHR_mesh_quantization", "KHR_materials_unlit",
                      "KHR_materials_emissive_strength", "KHR_materials_pbrSpecularGlossiness",
                      "EXT_mesh_features", "EXT_structural_metadata")  # feature ids and classes: face labels


def gltf_json(path: Path) -> tuple[dict, bytes | None]:
    data = path.read_bytes()
    if path.suffix.lower() == ".gltf":
        try:
            return json.loads(data), None
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(path, f"cannot read GLTF file: {one_line(e)}") from None
    return parse_glb(data, path)


def parse_glb(data: bytes, path: Path) -> tuple[dict, bytes | None]:
    """(JSON chunk, BIN chunk or None) of GLB bytes; ``path`` names the file in errors."""
    if len(data) < 20 or data[:4] != b"glTF":
        raise InputError(path, "cannot read GLB file: no 'glTF' magic")
    version = struct.unpack_from("<I", data, 4)[0]
    if version == 1:
        raise InputError(path, "GLB is glTF 1.0; only glTF 2.0 is read (upgrade it, e.g. with 3d-tiles-tools)")
    if version != 2:
        raise InputError(path, f"cannot read GLB file: unknown version {version}")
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
                raise InputError(path, f"cannot read GLB file: {one_line(e)}") from None
        elif kind == b"BIN\x00":
            binary = chunk
        off += 8 + ((n + 3) & ~3)
    if js is None:
        raise InputError(path, "cannot read GLB file: no JSON chunk")
    return js, binary


def check_gltf_extensions(js: dict, path: Path, also: tuple[str, ...] = ()) -> None:
    """Refuse what trimesh would read wrongly without a word: a required extension not read
    here (``also``: more that the caller applies), normalized integer positions, Draco
    without DracoPy."""
    required = js.get("extensionsRequired") or []
    for ext in required:
        if ext not in SUPPORTED_REQUIRED + also:
            raise InputError(path, f"glTF requires extension '{ext}', which is not supported "
                                   f"(supported: {', '.join(SUPPORTED_REQUIRED + also)})")
    accessors = js.get("accessors") or []
    for mesh in js.get("meshes") or []:
        for prim in mesh.get("primitives") or []:
            k = (prim.get("attributes") or {}).get("POSITION")
            if isinstance(k, int) and 0 <= k < len(accessors) and accessors[k].get("normalized"):
                raise InputError(path, "positions are normalized integers (KHR_mesh_quantization), "
                                       "which are not dequantized here")
    if "KHR_draco_mesh_compression" in (js.get("extensionsUsed") or []) + list(required):
        try:
            import DracoPy  # noqa: F401  (trimesh decodes Draco through it)
        except ImportError:
            raise InputError(path, "meshes are Draco-compressed; install DracoPy "
                                   "(pip install 'meshloc[draco]') to read them") from None


def check_gltf_images(path: Path, root: Path | None = None, allow_outside: bool = False,
                      parsed: tuple[dict, bytes | None] | None = None, also: tuple[str, ...] = ()) -> None:
    """Check that every image the file holds or names exists and is an image (trimesh drops bad
    ones), its extensions (:func:`check_gltf_extensions`), and that every file URI (images and
    buffers, which trimesh reads next) stays inside ``root`` (default: the file's folder) unless
    ``allow_outside``. ``parsed`` is the file's (JSON, BIN chunk) when already read (GLB inside a
    3D Tiles b3dm)."""
    js, binary = gltf_json(path) if parsed is None else parsed
    check_gltf_extensions(js, path, also)
    root = path.parent if root is None else root
    for i, buf in enumerate(js.get("buffers") or []):
        if isinstance(buf, dict) and isinstance(buf.get("uri"), str):
            _gltf_uri_file(buf["uri"], path, f"buffer {i}", root, allow_outside)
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
                    raw = _gltf_uri_bytes(buf["uri"], path, f"buffer {view['buffer']}", root, allow_outside)
                elif binary is not None:
                    raw = binary
                else:
                    raise KeyError("GLB BIN chunk")
                start = view.get("byteOffset", 0)
                blob = raw[start: start + view["byteLength"]]
            except (KeyError, IndexError, TypeError) as e:
                raise InputError(path, f"{what}: bad bufferView ({one_line(e)})") from None
        elif "uri" in img:
            blob = _gltf_uri_bytes(img["uri"], path, what, root, allow_outside)
        else:
            raise InputError(path, f"{what} has neither a uri nor a bufferView")
        check_image_bytes(blob, path, what)


def _gltf_uri_file(uri: str, path: Path, what: str, root: Path, allow_outside: bool) -> Path | None:
    """The file a (non-data) URI names, confined to ``root``; None for a data URI."""
    from urllib.parse import unquote, urlsplit

    if uri.startswith("data:"):
        return None
    if urlsplit(uri).scheme:  # http:, file:, C:\ ... are never read
        raise InputError(path, f"{what}: URI '{uri[:80]}' is not a relative file path")
    short = what.split(" (")[0]  # "image 0", without the name: the URI follows
    return resolve_inside(root, unquote(uri), f"{short} URI", allow_outside, source=path, base=path.parent)


def _gltf_uri_bytes(uri: str, path: Path, what: str, root: Path, allow_outside: bool) -> bytes:
    import base64

    if uri.startswith("data:"):
        try:
            return base64.b64decode(uri.split(",", 1)[1])
        except Exception as e:
            raise InputError(path, f"{what}: bad data URI ({one_line(e)})") from None
    f = _gltf_uri_file(uri, path, what, root, allow_outside)
    if not f.is_file():
        raise InputError(path, f"{what}: file '{uri}' not found ({f})")
    return f.read_bytes()


def declared_frame(tscene) -> tuple[np.ndarray | None, str | None]:
    """(origin, crs) that :func:`save_glb` stored in a loaded trimesh scene's extras, else None."""
    meta = (tscene.metadata or {}).get("meshloc") or {}
    origin = origin_array(meta["origin"]) if "origin" in meta else None
    return origin, meta.get("crs") or None


def declared_labels(tscene) -> tuple[dict[int, str], dict[str, int]] | None:
    """(label table id -> name, node name -> id) that :func:`glb_bytes` stored in a loaded trimesh
    scene's extras, else None (a file from another writer: labels come from names)."""
    meta = (tscene.metadata or {}).get("meshloc") or {}
    table, nodes = meta.get("labels"), meta.get("label_nodes")
    if not isinstance(table, dict) or not isinstance(nodes, dict):
        return None
    try:
        return {int(k): str(v) for k, v in table.items()}, {str(k): int(v) for k, v in nodes.items()}
    except (TypeError, ValueError):
        return None


def label_from_names(*names: str) -> int | None:
    """The semantic label id the first name that holds a label word gives, else None."""
    ids = {v: k for k, v in SEMANTIC_LABELS.items()}
    for n in names:
        m = _NAME_LABEL_RE.search(str(n))
        if m:
            return ids[(m.group(1) or m.group(2)).lower()]
    return None


# ---------------------------------------------------------------------------- writing
def save_glb(scene: MeshScene, path: Path) -> None:
    """One GLB, a node per part and label (see :func:`meshloc.meshes.io.save_scene`)."""
    extras = {"origin": [float(x) for x in scene.origin], "crs": scene.crs}
    with atomic_path(path) as tmp:
        tmp.write_bytes(glb_bytes(scene.parts, scene.label_names, extras))


def glb_bytes(parts: list[MeshPart], label_names: dict[int, str], extras: dict | None = None,
              draco: bool = False) -> bytes:
    """GLB of parts as they are (no axis change), a node per part and label; ``extras`` go to
    the scene extras under ``"meshloc"``; ``draco`` compresses the meshes (needs DracoPy)."""
    import trimesh
    from PIL import Image
    from trimesh.visual import ColorVisuals, TextureVisuals
    from trimesh.visual.material import PBRMaterial

    out = trimesh.Scene()
    used: set[str] = set()
    table: dict[str, str] = {}  # the labels written, id -> name, and node -> id (read back by declared_labels)
    label_nodes: dict[str, int] = {}
    for part in parts:
        # GLB has no per-face attributes: one node per label, named after it (read back by name)
        labels = part.face_labels if part.face_labels is not None else np.full(part.n_faces, -1, np.int32)
        for lab in np.unique(labels):
            sel = np.flatnonzero(labels == lab)
            name = label_names.get(int(lab), f"label{int(lab)}") if lab >= 0 else unlabelled_name(part.name)
            if lab >= 0:
                table[str(int(lab))] = name
            node = name
            k = 1
            while node in used:
                node, k = f"{name}_{k}", k + 1
            used.add(node)
            if lab >= 0:
                label_nodes[node] = int(lab)
            sub = MeshPart(part.name, part.vertices, part.faces[sel], uv=part.uv, texture=part.texture,
                           colors=part.colors,
                           face_colors=None if part.face_colors is None else part.face_colors[sel])
            if sub.face_colors is not None:  # glTF only has vertex colours
                sub = unmerge_face_colors(sub)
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
    if extras is not None or table:
        out.metadata["meshloc"] = {**(extras or {}), **({"labels": table, "label_nodes": label_nodes} if table else {})}
    return out.export(file_type="glb", extension_draco=draco)


def unlabelled_name(name: str) -> str:
    """A part name that will not be read back as a label."""
    clean = re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "part"
    return _NAME_LABEL_RE.sub(lambda m: m.group(0)[0] + "_" + m.group(0)[1:].lower(), clean)
