"""Operator commands (GroundCommand): their names, the arguments they take and the parsing of them."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

OPERATOR_COMMANDS = ("start", "land", "hover", "abort", "resume", "set")
SETTABLE = ("k", "ki", "kp", "omega_star")


def parse_key_values(args: Sequence[str]) -> dict[str, str]:
    """GroundCommand.args ["KEY=VALUE", ...] as a dict; raises ValueError on an item without '='."""
    out: dict[str, str] = {}
    for item in args:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"argument {item!r} is not KEY=VALUE")
        out[key.strip()] = value.strip()
    return out



def parse_gains(args: Mapping[str, str]) -> dict[str, float]:
    """The gains of `set KEY=VALUE...`: all of them or none; raises ValueError with the refusal."""
    allowed = ", ".join(SETTABLE)
    if not args:
        raise ValueError(f"set refused: no KEY=VALUE given (allowed: {allowed})")
    unknown = sorted(k for k in args if k not in SETTABLE)
    if unknown:
        raise ValueError(f"set refused: unknown key(s) {', '.join(unknown)} (allowed: {allowed})")
    values: dict[str, float] = {}
    for key in sorted(args):
        text = args[key]
        try:
            value = float(text)
        except (TypeError, ValueError):
            raise ValueError(f"set refused: {key}={text!r} is not a number") from None
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"set refused: {key} must be positive and finite, got {text!r}")
        values[key] = value
    return values
