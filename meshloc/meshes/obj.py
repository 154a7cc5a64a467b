"""OBJ + MTL: the material libraries and ``map_Kd`` textures an OBJ names, checked and loaded.

Reading is trimesh's. It silently skips a material library or texture it cannot find or
parse (``map_Kd -s 1 1 1 file.png``: options before the name), so every ``mtllib`` and
``map_Kd`` is checked here first and a texture trimesh dropped is attached afterwards.
"""

from __future__ import annotations

import re
from pathlib import Path

from meshloc.errors import InputError
from meshloc.meshes.raw import RawPart, attach_texture, check_image_file, one_line
from meshloc.util.paths import resolve_inside

# MTL texture options and how many arguments each takes (the file name follows them)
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


def check_obj_materials(path: Path, root: Path | None = None, allow_outside: bool = False) -> dict[str, Path]:
    """Check every mtllib and map_Kd an OBJ names; return {material name: texture path}.

    Each must resolve inside ``root`` (default: the OBJ's folder) unless ``allow_outside``.
    """
    root = path.parent if root is None else root
    textures: dict[str, Path] = {}
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        raise InputError(path, f"cannot read: {one_line(e)}") from None
    libs = [ln.split(None, 1)[1].strip() for ln in text.splitlines()
            if ln.startswith("mtllib") and len(ln.split(None, 1)) == 2]
    for lib in libs:
        mtl = resolve_inside(root, lib.replace("\\", "/"), "material library", allow_outside, source=path,
                             base=path.parent)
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
                if not name:
                    raise InputError(mtl, "map_Kd names no texture file", line=lineno)
                img = resolve_inside(root, name, "map_Kd texture", allow_outside, source=mtl, line=lineno,
                                     base=mtl.parent)
                if not img.is_file():
                    raise InputError(mtl, f"map_Kd texture '{name}' not found ({img})", line=lineno)
                check_image_file(img, mtl, "map_Kd texture")
                if current is not None:
                    textures[current] = img
    return textures


def fill_obj_texture(part: RawPart, geom, textures: dict[str, Path]) -> None:
    """trimesh silently skips a map_Kd it cannot parse (options before the name): load it here."""
    mat = getattr(geom.visual, "material", None)
    img_path = textures.get(getattr(mat, "name", None)) if mat is not None else None
    if part.texture is None and img_path is not None:
        attach_texture(part, geom, img_path)  # without UVs the material colour stays
