"""The moving-deck's config: the deck.* section (rig/config_schema.py holds the docs and ranges;
defaults equal the schema's, a test checks), its motion tables read as motion components."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from protocol.schema_fields import schema_field
from services.moving_deck.motion import Component, DeckMotion, Term, VelocitySegment

_TERM_KEYS = ("amplitude", "frequency_hz", "phase", "start", "stop", "ramp")
_SEGMENT_KEYS = ("velocity", "start", "stop", "ramp")


def component_from_table(table: Mapping[str, Any]) -> Component:
    """A motion table as the schema fills it (every key present): a VelocitySegment when its velocity
    is not 0, else a Term; the keys of the other kind are ignored."""
    if table.get("velocity"):
        return VelocitySegment(**{k: float(table[k]) for k in _SEGMENT_KEYS})
    return Term(**{k: float(table[k]) for k in _TERM_KEYS})


def _components(items: Sequence[Any]) -> tuple[Component, ...]:
    return tuple(c if isinstance(c, Term | VelocitySegment) else component_from_table(c) for c in items)


def _lateral(items: Sequence[Any]) -> tuple[tuple[str, Component], ...]:
    out = []
    for item in items:
        axis, c = (item["axis"], component_from_table(item)) if isinstance(item, Mapping) else item
        if axis not in ("x", "y"):
            raise ValueError(f"lateral component needs axis 'x' or 'y', got {axis!r}")
        out.append((axis, c))
    return tuple(out)


@dataclass(frozen=True)
class DeckConfig:
    z0: float = schema_field("deck", 0.0)  # (m, world NED z) mean deck height
    rate_hz: float = schema_field("deck", 120.0)  # (Hz) of rig/deck/odom
    # eq 22's terms; the schema's tables (dicts) become components in __post_init__.
    vertical: tuple[Component, ...] = schema_field(
        "deck", (Term(amplitude=0.1, frequency_hz=0.3, phase=-math.pi / 2, start=0.0),))
    lateral: tuple[tuple[str, Component], ...] = schema_field("deck", ())  # (axis, component)

    def __post_init__(self) -> None:
        object.__setattr__(self, "vertical", _components(self.vertical))
        object.__setattr__(self, "lateral", _lateral(self.lateral))

    def motion(self) -> DeckMotion:
        return DeckMotion(vertical=self.vertical, lateral_x=[c for a, c in self.lateral if a == "x"],
                          lateral_y=[c for a, c in self.lateral if a == "y"], z0=self.z0)
