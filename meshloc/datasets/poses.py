"""Pose files in the visuallocalization.net format: ``name qw qx qy qz tx ty tz`` per line.

Poses map local world coordinates to the camera (``X_cam = R(q) X_world + t``), see
DATASET.md. Names are image paths relative to ``queries/``: they may contain ``/`` but no
whitespace. Lines starting with ``#`` and blank lines are ignored.

The small parsing helpers here (:func:`data_lines`, :func:`parse_number`, :func:`parse_int`,
:func:`check_name`) are shared with the other readers of the room (dataset, priors, rigs) so
that every text file of a dataset reports errors the same way: ``path:line: problem``.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Iterator, Mapping
from pathlib import Path, PurePosixPath

import numpy as np

from meshloc.errors import InputError
from meshloc.util.files import write_text_atomic
from meshloc.geometry.pose import Pose, PoseError

# A quaternion read from a file must be unit up to this tolerance; a larger deviation means
# the file is not what it claims (e.g. columns shifted), so we refuse instead of normalising.
QUAT_NORM_TOL = 1e-3

POSE_COLUMNS = ("qw", "qx", "qy", "qz", "tx", "ty", "tz")


def data_lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    """(1-based line number, whitespace-split tokens) for each non-blank, non-comment line."""
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM from Windows editors is not part of a name
    except UnicodeDecodeError as e:
        raise InputError(path, f"not UTF-8 text ({e.reason})") from None
    except OSError as e:
        raise InputError(path, f"cannot read: {e.strerror or e}") from None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if s and not s.startswith("#"):
            yield lineno, s.split()


def parse_number(text: str, what: str | None, path: Path, line: int) -> float:
    """A finite float, or an InputError naming the column ``what`` (None: the caller names it)."""
    try:
        v = float(text)
    except ValueError:
        raise InputError(path, f"non-numeric value {text!r}" + (f" for {what}" if what else ""), line) from None
    if not math.isfinite(v):
        raise InputError(path, f"{what or 'value'} is {text!r}; values must be finite", line)
    return v


def check_name(name: str, path: Path, line: int | None) -> None:
    """A query or image name: a relative path inside queries/ with '/' separators, no whitespace."""
    if not name or any(c.isspace() for c in name):
        raise InputError(path, f"name {name!r} may not be empty or contain whitespace", line)
    p = PurePosixPath(name)
    if p.is_absolute() or ".." in p.parts or "\\" in name:
        raise InputError(path, f"name {name!r} must be a relative path inside queries/ (using '/')", line)


def parse_int(text: str, what: str, path: Path, line: int) -> int:
    """An integer, or an InputError naming the column ``what``."""
    try:
        return int(text)
    except ValueError:
        raise InputError(path, f"{what} must be an integer, got {text!r}", line) from None


def parse_pose(tokens: list[str], path: Path, line: int) -> Pose:
    """The 7 numbers ``qw qx qy qz tx ty tz`` -> Pose (quaternion must be unit within tolerance)."""
    if len(tokens) != 7:
        raise InputError(path, f"expected 7 pose values 'qw qx qy qz tx ty tz', got {len(tokens)}", line)
    vals = [parse_number(tok, col, path, line) for tok, col in zip(tokens, POSE_COLUMNS)]
    q = np.array(vals[:4])
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise InputError(path, f"quaternion ({', '.join(tokens[:4])}) has norm {n:.6g}, expected 1", line)
    try:
        return Pose.from_qt(q / n, vals[4:])
    except PoseError as e:  # unreachable for a unit quaternion, kept for a clear message
        raise InputError(path, str(e), line) from None


def read_poses(path: str | Path, names: Collection[str] | None = None) -> dict[str, Pose]:
    """Read a pose file. With ``names``, a pose whose name is not among them is an error."""
    path = Path(path)
    out: dict[str, Pose] = {}
    first_line: dict[str, int] = {}
    for lineno, tok in data_lines(path):
        if len(tok) != 8:
            raise InputError(path, f"expected 8 columns 'name qw qx qy qz tx ty tz', got {len(tok)}", lineno)
        name = tok[0]
        if name in out:
            raise InputError(path, f"duplicate name {name!r} (first on line {first_line[name]})", lineno)
        if names is not None and name not in names:
            raise InputError(path, f"name {name!r} is not in the query list", lineno)
        out[name] = parse_pose(tok[1:], path, lineno)
        first_line[name] = lineno
    return out


def format_pose(name: str, pose: Pose) -> str:
    """One pose-file line. Refuses names that the format cannot carry."""
    if not name or any(c.isspace() for c in name):
        raise ValueError(f"pose names may not be empty or contain whitespace: {name!r}")
    return pose.to_line(name)


def write_poses(path: str | Path, poses: Mapping[str, Pose], header: str | None = None) -> None:
    """Write ``poses`` atomically, in the mapping's order; ``header`` becomes ``#`` comment lines."""
    lines = [f"# {h}".rstrip() for h in header.splitlines()] if header else []
    lines += [format_pose(name, pose) for name, pose in poses.items()]
    write_text_atomic(path, "\n".join(lines) + ("\n" if lines else ""))
