"""The folder convention every meshloc database shares: a ``manifest.json`` written last.

Three kinds of folder are databases a localizer loads:

- the outdoor map (``meshloc map build``, format ``meshloc-map``): views, global
  descriptors, a FAISS index, the fitted descriptor;
- the panoramic map (``meshloc map build --panorama``): the *same* format on purpose, one
  EQUIRECTANGULAR view per point described by ``pano-strip``, so every map tool reads it;
- the indoor panorama database (``meshloc indoor build``, format ``meshloc-indoor-db``):
  per-column feature rings instead of global descriptors, because its retrieval is a
  masked circular correlation over yaw, not a nearest-neighbour search over vectors.

All three write their files first and ``manifest.json`` last, atomically, with ``format``,
``format_version`` and ``status: "complete"``; a folder without such a manifest is refused
(an interrupted build is never loaded by mistake). :func:`read_manifest` is the one check.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from meshloc.errors import InputError
from meshloc.util.files import write_json_atomic

MANIFEST = "manifest.json"
COMPLETE = "complete"


def write_manifest(folder: str | Path, format: str, version: int, fields: dict[str, Any]) -> Path:
    """Write ``folder/manifest.json`` (atomically, last) marking the folder a complete ``format``."""
    path = Path(folder) / MANIFEST
    write_json_atomic(path, {"format": format, "format_version": version, "status": COMPLETE, **fields})
    return path


def read_manifest(folder: str | Path, format: str, version: int, what: str,
                  missing_hint: str = "") -> dict[str, Any]:
    """The manifest of a complete ``format`` folder, or :class:`InputError` saying why it is not one.

    ``what`` names the folder kind in messages ("map", "indoor database"); ``missing_hint`` is
    added when there is no manifest at all (e.g. how to build or resume one).
    """
    root = Path(folder)
    path = root / MANIFEST
    if not root.is_dir():
        raise InputError(root, f"{what} folder not found")
    if not path.is_file():
        raise InputError(path, f"no manifest: {missing_hint or f'not a complete {what}'}")
    try:
        m = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(path, f"unreadable manifest (invalid JSON: {e.msg})", e.lineno) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, f"unreadable manifest ({type(e).__name__}: {e})") from None
    if not isinstance(m, dict) or m.get("format") != format:
        raise InputError(path, f"not a {format} manifest")
    if m.get("format_version") != version:
        raise InputError(path, f"unknown {what} format version {m.get('format_version')!r}; "
                               f"this meshloc reads version {version}")
    if m.get("status") != COMPLETE:
        raise InputError(path, f"{what} build is not complete (status {m.get('status')!r})")
    return m
