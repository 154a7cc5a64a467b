"""``meshloc presets``: print the named settings (city, drone, indoor) the commands start from."""

from __future__ import annotations

import json
from typing import Optional

import typer

from meshloc.commands import fail, user_errors


def all_presets() -> dict[str, dict[str, dict]]:
    """stage -> preset name -> plain dict of settings."""
    from meshloc.evaluation.indoor import PRESETS as INDOOR
    from meshloc.localization.config import PRESETS as LOCALIZE
    from meshloc.mapping.config import PRESETS as MAP, map_config_from_preset

    return {"map": {k: map_config_from_preset(k).to_json() for k in MAP}, "localize": LOCALIZE, "indoor": INDOOR}


def register(app: typer.Typer) -> None:
    @app.command("presets")
    @user_errors
    def presets_cmd(name: Optional[str] = typer.Argument(None, help="Only this preset (city, drone, indoor, indoor-320, indoor-photos, indoor-photos-check, indoor-photos-strict).")) -> None:
        """Print the named presets as JSON: `map build --preset`, `localize --preset`, `ablate --preset` and
        `indoor eval --preset` start from them, and every option overrides one key."""
        out = {stage: {k: v for k, v in ps.items() if name is None or k == name} for stage, ps in all_presets().items()}
        out = {stage: ps for stage, ps in out.items() if ps}
        if not out:
            raise fail(f"no preset named {name!r}")
        typer.echo(json.dumps(out, indent=2, default=list))
