"""Atomic file writes (temporary file beside the target, then rename) and content hashes.

``fsync=True`` makes a write durable, not only atomic: the temporary file is flushed to disk
before the rename and the folder after it, so that a file a later write depends on (a
manifest naming it) cannot be lost in a crash that keeps the later one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
from pathlib import Path
from typing import Any, Iterator

import numpy as np


def _create_temp(path: Path) -> Path:
    """Create an empty ``.NAME.RANDOM.tmpSUFFIX`` beside ``path`` with the umask's permissions.

    ``os.open(..., 0o666)`` lets the kernel apply the process umask, so the umask is never
    read or changed (``os.umask`` is process-wide: toggling it races with other threads).
    O_EXCL makes the name ours; the suffix is kept for writers that pick the format by it.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(4)}.tmp{path.suffix}"
        try:
            fd = os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return tmp
    raise FileExistsError(f"{path.parent}: could not create a temporary file for {path.name}")


def fsync_file(path: str | Path) -> None:
    """Flush a written file's data to disk."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_BINARY", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | Path) -> None:
    """Flush a folder's entries (a rename into it, a new file) to disk; a no-op where folders
    cannot be opened (Windows, where a rename is durable once it returns)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except (PermissionError, IsADirectoryError):  # pragma: no cover - Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems that do not sync folders
        pass
    finally:
        os.close(fd)


def fsync_tree(root: str | Path, skip: tuple[str, ...] = ()) -> None:
    """fsync every file and folder below ``root`` (and ``root``), except the top-level entries ``skip``."""
    root = Path(root)
    for dirpath, dirnames, filenames in os.walk(root):
        if Path(dirpath) == root:
            dirnames[:] = [d for d in dirnames if d not in skip]
            filenames = [f for f in filenames if f not in skip]
        for name in filenames:
            p = Path(dirpath) / name
            if p.is_file() and not p.is_symlink():
                fsync_file(p)
        fsync_dir(dirpath)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path in the same folder; on success it replaces ``path`` (durably with ``fsync``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = _create_temp(path)
    try:
        yield tmp_path
        if fsync:
            fsync_file(tmp_path)
        os.replace(tmp_path, path)
        if fsync:
            fsync_dir(path.parent)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes_atomic(path: str | Path, data: bytes, *, fsync: bool = False) -> None:
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | Path, text: str, *, fsync: bool = False) -> None:
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_text(text)


def json_text(obj: Any) -> str:
    """The text :func:`write_json_atomic` writes (indented; numpy scalars and arrays, paths as JSON)."""
    return json.dumps(obj, indent=2, default=_json_default) + "\n"


def write_json_atomic(path: str | Path, obj: Any, *, fsync: bool = True) -> None:
    write_text_atomic(path, json_text(obj), fsync=fsync)


def save_npy_atomic(path: str | Path, array: np.ndarray, *, fsync: bool = True) -> None:
    with atomic_path(path, fsync=fsync) as tmp:
        with open(tmp, "wb") as f:
            np.save(f, array)


def save_npz_atomic(path: str | Path, *, fsync: bool = True, **arrays: np.ndarray) -> None:
    """``np.savez`` (uncompressed) atomically; written through a file object so no ".npz" is appended."""
    with atomic_path(path, fsync=fsync) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def sha256_file(path: str | Path, block: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def tree_fingerprint(folder: str | Path) -> str:
    """SHA-256 over the relative names and contents of the files below ``folder``, in name order."""
    folder = Path(folder)
    h = hashlib.sha256()
    for p in sorted(q for q in folder.rglob("*") if q.is_file()):
        h.update(p.relative_to(folder).as_posix().encode() + b"\0")
        with open(p, "rb") as f:
            while block := f.read(1 << 22):
                h.update(block)
    return h.hexdigest()


def canonical_hash(obj: Any) -> str:
    """SHA-256 of the canonical JSON of ``obj`` (sorted keys, no whitespace, ``str`` for the rest)."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
