"""Errors that reach the user as one clear line naming the file and the problem."""

from __future__ import annotations

from pathlib import Path


class MeshlocError(Exception):
    """Base class for user-facing errors (the CLI prints them as one line, exit code 2)."""


class InputError(MeshlocError, ValueError):
    """Bad input data: ``InputError(path, "problem", line=12)`` -> "path:12: problem"."""

    def __init__(self, path: str | Path | None, problem: str, line: int | None = None) -> None:
        self.path = None if path is None else Path(path)
        self.problem = problem
        self.line = line
        where = "" if path is None else (f"{path}:{line}: " if line is not None else f"{path}: ")
        super().__init__(f"{where}{problem}")


class Interrupted(MeshlocError):
    """A run stopped by SIGINT/SIGTERM after keeping what it finished (the CLI exits 130)."""

    exit_code = 130
