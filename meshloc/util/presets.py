"""Named presets as plain dicts (as hloc's ``confs``): merge overrides, build nested configs.

A preset is a dict of a frozen dataclass's fields whose nested dataclass fields are dicts
too, so it prints, diffs and stores as JSON; :func:`build` turns it back into the dataclass.
"""

from __future__ import annotations

import copy
import dataclasses
import types
import typing
from typing import Any, Mapping

from meshloc.errors import MeshlocError


def merge(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` applied; nested dicts are merged key by key."""
    out = copy.deepcopy(dict(base))
    for k, v in overrides.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def to_dict(config: Any) -> dict[str, Any]:
    """A dataclass as a nested plain dict (tuples kept)."""
    return dataclasses.asdict(config)


def _dataclass_of(t: Any) -> type | None:
    """The dataclass a field holds: ``X`` for ``X`` and for an optional ``X | None``, else None."""
    if dataclasses.is_dataclass(t):
        return t
    if typing.get_origin(t) in (typing.Union, types.UnionType):
        found = [a for a in typing.get_args(t) if dataclasses.is_dataclass(a)]
        return found[0] if len(found) == 1 else None
    return None


def build(cls: type, d: Mapping[str, Any], where: str | None = None) -> Any:
    """``cls(**d)`` with nested dataclass fields built from their dicts; an unknown key is refused
    with a one-line error naming it and the known ones."""
    where = where or cls.__name__
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise MeshlocError(f"{where}: unknown setting {unknown[0]!r}; known: {', '.join(sorted(fields))}")
    kw = {}
    for k, v in d.items():
        t = hints.get(k)
        nested = _dataclass_of(t)
        if isinstance(v, Mapping) and nested is not None:
            v = build(nested, v, f"{where}.{k}")
        elif isinstance(v, list) and typing.get_origin(t) is tuple:
            v = tuple(v)
        kw[k] = v
    return cls(**kw)
