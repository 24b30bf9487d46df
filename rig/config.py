"""Load, override and validate the rig configuration (TOML).

Every key is declared in rig.config_schema; an unknown key or a bad value fails at load with the
offending key named. The resolved config is a plain nested dict (JSON-serialisable).
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from protocol.config_keys import Key
from rig.config_schema import SCHEMA


class ConfigError(ValueError):
    """A configuration key is unknown or has a bad value; the message names the key."""


def defaults() -> dict[str, Any]:
    return _defaults(SCHEMA)


def _defaults(schema: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, spec in schema.items():
        if isinstance(spec, dict):
            out[name] = _defaults(spec)
        elif spec.type == "table":
            out[name] = _defaults(spec.schema)
        elif spec.type == "tables":
            out[name] = [{**_defaults(spec.schema), **item} for item in spec.default]
        else:
            out[name] = copy.deepcopy(spec.default)
    return out


def parse_value(text: str) -> Any:
    """A --set value is a TOML value; a bare word that is not valid TOML is taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if text and all(c.isalnum() or c in "-_./:*" for c in text):
            return text
        raise ConfigError(f"cannot parse value {text!r} (a TOML value: number, \"string\", [array], "
                          "{ inline = table })") from None


def parse_set(item: str) -> tuple[str, Any]:
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
    return key.strip(), parse_value(value.strip())


def load(path: str | Path | None = None, sets: Iterable[str] = (), **overrides: Any) -> dict[str, Any]:
    """Defaults, then the TOML file, then each --set KEY=VALUE, then keyword overrides (dotted keys
    with '__' in place of '.'), validated."""
    cfg = defaults()
    if path:
        p = Path(path)
        try:
            user = tomllib.loads(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {p}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: {exc}") from None
        _merge(cfg, user, SCHEMA, "")
    for item in sets:
        key, value = parse_set(item)
        set_key(cfg, key, value)
    for key, value in overrides.items():
        set_key(cfg, key.replace("__", "."), value)
    validate(cfg)
    return cfg


def set_key(cfg: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node: Any = cfg
    schema: Any = SCHEMA
    for i, part in enumerate(parts):
        spec = schema.get(part) if isinstance(schema, dict) else None
        if spec is None:
            raise ConfigError(f"unknown key {'.'.join(parts[: i + 1])!r}{_hint(schema, part)}")
        last = i == len(parts) - 1
        if isinstance(spec, dict) or (isinstance(spec, Key) and spec.type == "table"):
            sub = spec if isinstance(spec, dict) else spec.schema
            if last:
                if not isinstance(value, dict):
                    raise ConfigError(f"{dotted}: expected a table")
                _merge(node[part], value, sub, dotted + ".")
                return
            node, schema = node[part], sub
            continue
        if not last:
            raise ConfigError(f"unknown key {dotted!r}: {'.'.join(parts[: i + 1])} is a value")
        node[part] = _coerce(spec, value, dotted)
        return


def _merge(cfg: dict[str, Any], user: dict[str, Any], schema: dict[str, Any], prefix: str) -> None:
    for name, value in user.items():
        spec = schema.get(name)
        key = prefix + name
        if spec is None:
            raise ConfigError(f"unknown key {key!r}{_hint(schema, name)}")
        if isinstance(spec, dict) or spec.type == "table":
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a table")
            _merge(cfg[name], value, spec if isinstance(spec, dict) else spec.schema, key + ".")
        else:
            cfg[name] = _coerce(spec, value, key)


REMOVED = {"lockstep.order": "the lockstep order is derived from each service's declared interface "
           "(protocol.interface: ServiceInterface.lockstep), not configured"}


def _hint(schema: Any, name: str) -> str:
    for key, why in REMOVED.items():
        if key.endswith("." + name) and schema is SCHEMA.get(key.split(".")[0]):
            return f": {why}"
    if not isinstance(schema, dict):
        return ""
    import difflib

    close = difflib.get_close_matches(name, list(schema), n=1)
    return f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(sorted(schema))})"


def _coerce(spec: Key, value: Any, key: str) -> Any:
    t = spec.type
    if t == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        value = float(value)
        if math.isnan(value):
            raise ConfigError(f"{key}: NaN is not allowed")
        _bounds(spec, value, key)
        return value
    if t == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        _bounds(spec, value, key)
        return value
    if t == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if t == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        if spec.choices and value not in spec.choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(spec.choices)}")
        return value
    if t == "vec3":
        if (not isinstance(value, list) or len(value) != 3
                or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
            raise ConfigError(f"{key}: expected [x, y, z] numbers, got {value!r}")
        out = [float(v) for v in value]
        if not all(math.isfinite(v) for v in out):
            raise ConfigError(f"{key}: values must be finite")
        return out
    if t == "floats":
        if not isinstance(value, list) or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                                  for v in value):
            raise ConfigError(f"{key}: expected an array of numbers, got {value!r}")
        return [float(v) for v in value]
    if t == "strs":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{key}: expected an array of strings, got {value!r}")
        return list(value)
    if t == "tables":
        if isinstance(value, dict):
            value = [value]
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            raise ConfigError(f"{key}: expected an array of tables, got {value!r}")
        out_list = []
        for i, item in enumerate(value):
            entry = _defaults(spec.schema)
            _merge(entry, item, spec.schema, f"{key}[{i}].")
            out_list.append(entry)
        return out_list
    raise AssertionError(t)


def _bounds(spec: Key, value: float, key: str) -> None:
    if spec.min is not None and value < spec.min:
        raise ConfigError(f"{key}: {value} is below the minimum {spec.min}")
    if spec.max is not None and value > spec.max:
        raise ConfigError(f"{key}: {value} is above the maximum {spec.max}")


def validate(cfg: dict[str, Any]) -> None:
    """Cross-key checks that a single key's spec cannot express."""
    from rig.config_schema import SERVICES

    for i, link in enumerate(cfg["links"]):
        if not link["topic"]:
            raise ConfigError(f"links[{i}].topic: required")
        sub = link["subscriber"]
        if sub != "*" and sub not in SERVICES:
            raise ConfigError(f"links[{i}].subscriber: unknown service {sub!r}")
    from rig.runtime.realtime import parse_cpus

    for name in SERVICES:
        try:
            parse_cpus(cfg["services"][name]["cpus"])
        except ValueError as exc:
            raise ConfigError(f"services.{name}.cpus: {exc}") from None
    v = cfg["vehicle"]
    if v["thrust_max"] <= v["thrust_min"]:
        raise ConfigError("vehicle.thrust_max: must exceed vehicle.thrust_min")
    for i, term in enumerate(cfg["deck"]["vertical"] + cfg["deck"]["lateral"]):
        if term["stop"] <= term["start"]:
            raise ConfigError(f"deck term {i}: stop must be after start")


def dumps(cfg: dict[str, Any]) -> str:
    return json.dumps(cfg, indent=2, sort_keys=True, default=_json_default)


def _json_default(o: Any) -> Any:
    raise TypeError(o)


def loads_resolved(text: str) -> dict[str, Any]:
    """Read a resolved config written by dumps() (Infinity survives JSON round trips in Python)."""
    return json.loads(text)
