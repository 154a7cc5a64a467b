"""CLI command groups; each module exposes ``register(app)``.

Commands wrap their body with :func:`user_errors` so that a :class:`~meshloc.errors.MeshlocError`
reaches the user as one line ``error: ...`` on stderr with exit code 2, not a traceback.

Holds: The CLI only: parse options, call the library, print; no library logic lives here.
May import: any room.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import typer

from meshloc.errors import Interrupted, MeshlocError

F = TypeVar("F", bound=Callable)

USER_ERROR_EXIT = 2

# Flags shared by the commands that read datasets / load descriptors (typer reuses Option objects).
ALLOW_OUTSIDE_PATHS = typer.Option(
    False, "--allow-outside-paths",
    help="Let paths the input names (dataset.json mesh/roads, glTF URIs, MTL textures, ZInD image paths, "
         "symlinked images) lead outside its folder; refused otherwise.")
ALLOW_NETWORK = typer.Option(
    None, "--allow-network", metavar="OWNER/NAME@COMMIT",
    help="Let a learned descriptor load its weights with torch.hub from this repository, pinned to a full "
         "commit hash (runs that repository's code). Never read from a map or settings file.")


def fail(message: str) -> typer.Exit:
    """Print ``error: message`` on stderr; ``raise fail(...)`` ends the command with exit code 2."""
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(USER_ERROR_EXIT)


def user_errors(func: F) -> F:
    """Decorator: MeshlocError -> one ``error:`` line and exit code 2; Interrupted -> one
    ``interrupted:`` line and exit code 130 (signature kept for typer)."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except Interrupted as e:  # finished work was kept; say where, exit like a shell does on SIGINT
            typer.echo(f"interrupted: {e}", err=True)
            raise typer.Exit(Interrupted.exit_code) from None
        except MeshlocError as e:
            raise fail(str(e)) from None

    return wrapper  # type: ignore[return-value]
