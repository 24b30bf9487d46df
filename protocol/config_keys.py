"""The building blocks of the config schema: a key's type, default, bounds and documentation.

They live in protocol/ so that a service can declare the config section it owns beside its code
(ServiceInterface.config_schema); rig/config_schema.py assembles the whole schema from the rig's own
sections and the services' declared ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Key:
    type: str  # float, int, str, bool, vec3, floats, strs, table, tables
    default: Any
    doc: str
    choices: tuple[str, ...] = ()
    min: float | None = None
    max: float | None = None
    schema: dict[str, Any] = field(default_factory=dict)  # for table / tables


def F(default: float, doc: str, min: float | None = None, max: float | None = None) -> Key:
    return Key("float", default, doc, min=min, max=max)


def I(default: int, doc: str, min: float | None = None, max: float | None = None) -> Key:  # noqa: E743
    return Key("int", default, doc, min=min, max=max)


def S(default: str, doc: str, choices: tuple[str, ...] = ()) -> Key:
    return Key("str", default, doc, choices=choices)


def B(default: bool, doc: str) -> Key:
    return Key("bool", default, doc)


def V(default: tuple[float, float, float], doc: str) -> Key:
    return Key("vec3", list(default), doc)
