"""The ``meshloc`` command line. Each area registers its commands from meshloc/commands/.

Command modules are imported lazily by name so that ``meshloc --help`` stays fast and a
broken optional stack (e.g. no GL) only affects the commands that need it.
"""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    help="Localize cameras against 3D meshes by rendering synthetic views and matching to them.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

# Each module defines `register(app: typer.Typer) -> None`.
COMMAND_MODULES = [
    "meshloc.commands.render",
    "meshloc.commands.dataset",
    "meshloc.commands.evaluate",
    "meshloc.commands.indoor",
    "meshloc.commands.map",
    "meshloc.commands.mesh",
    "meshloc.commands.localize",
    "meshloc.commands.synth",
    "meshloc.commands.ablate",
    "meshloc.commands.presets",
]

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
