"""Paths read from input files, confined to the folder that holds them.

A dataset folder names other files: dataset.json its meshes and roads, a glTF its buffers and
images, an MTL its textures, a ZInD tour its panoramas. A downloaded folder must not make
meshloc read ``/etc/...`` or ``../../elsewhere``, so every such path goes through
:func:`resolve_inside`, which refuses one that ends up outside the folder unless the user
passed ``--allow-outside-paths``.

Symlinks: the path is resolved (symlinks followed) *before* the check, so a link inside the
folder that points outside it is refused like ``..`` would be: an archive can carry symlinks
as easily as names. ``meshloc indoor zind --symlink`` writes such links on purpose (into the
tour it read); a dataset made that way loads with ``--allow-outside-paths``, and the error
says so.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath, PureWindowsPath

from meshloc.errors import InputError

OUTSIDE_HINT = "pass --allow-outside-paths to allow it"


def resolve_inside(root: str | Path, relative: str | Path, what: str, allow_outside: bool = False,
                   source: str | Path | None = None, line: int | None = None, base: str | Path | None = None) -> Path:
    """``base / relative`` (``base`` defaults to ``root``), refused with an InputError naming
    ``source`` (else ``root``) when it leads outside ``root``.

    ``what`` says what the path is ("mesh file", "glTF image 0"). With ``allow_outside`` any
    path is accepted (absolute ones too) and returned as joined. Returns the joined path, not
    the resolved one, so messages and manifests keep the names the user wrote.
    """
    root = Path(root)
    rel = str(relative)
    joined = Path(root if base is None else base) / rel
    if allow_outside:
        return joined
    where = root if source is None else source
    # an absolute path (POSIX or Windows, e.g. C:\x or \\server\share) is never inside by construction
    if PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).is_absolute() or PureWindowsPath(rel).drive:
        raise InputError(where, f"{what} '{rel}' is an absolute path; it must be inside {root} ({OUTSIDE_HINT})",
                         line)
    base = root.resolve()
    target = joined.resolve()  # follows symlinks: a link pointing outside is outside
    if target != base and not target.is_relative_to(base):
        link = " (through a symlink)" if ".." not in PurePosixPath(rel.replace("\\", "/")).parts else ""
        raise InputError(where, f"{what} '{rel}' resolves outside {root}{link} ({OUTSIDE_HINT})", line)
    return joined
