"""What the mesh format modules share: parts before the shift to the local frame, image checks.

:mod:`meshloc.meshes.io` turns every file into a :class:`RawFile` of :class:`RawPart` s
(float64 vertices, node transform applied) and only then shifts them into the scene's local
frame; the format modules (:mod:`~meshloc.meshes.ply`, :mod:`~meshloc.meshes.obj`,
:mod:`~meshloc.meshes.gltf`) fill in what trimesh does not read. Every problem raises
:class:`~meshloc.errors.InputError` naming the file.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from meshloc.errors import InputError
from meshloc.geometry.scene import MeshPart


@dataclass
class RawPart:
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
class RawFile:
    path: Path
    parts: list[RawPart]
    origin: np.ndarray | None = None  # declared by the file (meshloc writer)
    crs: str | None = None
    in_crs: bool = False  # vertices are CRS coordinates (3D Tiles from ECEF, CityJSON): always shifted
    label_names: dict[int, str] | None = None  # the file's own label table (CityJSON)


def one_line(e: BaseException) -> str:
    """The first line of an exception's message, at most 200 characters (for InputError)."""
    text = str(e).strip().splitlines()
    msg = text[0] if text else type(e).__name__
    return msg if len(msg) <= 200 else msg[:197] + "..."


def origin_array(origin) -> np.ndarray:
    """3 finite float64 numbers, or an InputError."""
    o = np.asarray(origin, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise InputError(None, f"origin must be 3 finite numbers, got {np.asarray(origin).tolist()}")
    return o


def raw_part(geom, T: np.ndarray, name: str, path: Path, texture_name: str | None = None) -> RawPart:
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


# ---------------------------------------------------------------------------- images
def image_to_rgb(image, path: Path, what: str, texture_name: str | None = None) -> np.ndarray:
    """A PIL image as (H, W, 3) uint8; decoding errors name the texture and the part."""
    try:
        return np.ascontiguousarray(np.asarray(image.convert("RGB"), dtype=np.uint8))
    except Exception as e:  # decoding is lazy in PIL: truncated/corrupt data fails here
        name = f"texture '{texture_name}'" if texture_name else "texture"
        raise InputError(path, f"{name} of '{what}' cannot be decoded: {one_line(e)}") from None


def check_image_file(img: Path, owner: Path, what: str) -> None:
    if not img.is_file():
        raise InputError(owner, f"{what} '{img.name}' not found ({img})")
    check_image_bytes(img.read_bytes(), owner, f"{what} '{img.name}'")


def check_image_bytes(blob: bytes, owner: Path, what: str) -> None:
    """Header and (PNG) chunk checks only: full decoding happens once, in :func:`image_to_rgb`,
    which reports truncated data."""
    from PIL import Image

    try:
        with Image.open(io.BytesIO(blob)) as im:
            im.verify()
    except Exception as e:
        raise InputError(owner, f"{what} is not a readable image: {one_line(e)}") from None


def attach_texture(part: RawPart, geom, img_path: Path) -> bool:
    """Load a texture trimesh did not attach; False when the mesh has no usable UVs."""
    from PIL import Image

    uv = getattr(geom.visual, "uv", None)
    if uv is None or len(uv) != len(part.vertices):
        return False
    with Image.open(img_path) as im:
        part.texture = image_to_rgb(im, img_path, part.name, img_path.name)
    part.uv = np.asarray(uv, np.float32)
    part.colors = None
    return True


# ---------------------------------------------------------------------------- saving
def unmerge_face_colors(part: MeshPart) -> MeshPart:
    """Give every face its own three vertices so face colours become vertex colours."""
    flat = part.faces.reshape(-1)
    return MeshPart(part.name, part.vertices[flat], np.arange(len(flat)).reshape(-1, 3),
                    colors=np.repeat(part.face_colors, 3, axis=0), face_labels=part.face_labels)
