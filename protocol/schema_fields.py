"""Config fields taken from the rig's schema (rig/config_schema.py), and the one generic builder: part of
what services share (protocol/), stdlib only; the runtime's validation limits are built with it too.

A field declared with `schema_field(section)` holds the schema key `section.NAME` (NAME without the
field's `prefix`, for sections flattened into one dataclass, or the `key` it names, for a field whose
name says more than its key) in the schema's unit; its default equals the schema's (a test checks
every one). A field declared with NESTED metadata is a dataclass built the same way. Every other field
is run-time state the node supplies. A conversion of units or of form lives beside the field: a
property, or the dataclass's __post_init__.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def schema_field(section: str, default: Any, *, prefix: str = "", key: str = "") -> Any:
    """A field holding the schema key `section.NAME` (NAME = `key`, or else the field name less `prefix`)."""
    return dataclasses.field(default=default, metadata={"section": section, "prefix": prefix, "key": key})


# Metadata of a field that is itself a dataclass of schema fields (with a default_factory).
NESTED = {"nested": True}


def schema_key(f: dataclasses.Field[Any]) -> str | None:
    """The dotted schema key of a dataclass field, or None for a run-time field."""
    section = f.metadata.get("section")
    if section is None:
        return None
    if f.metadata.get("key"):
        return f"{section}.{f.metadata['key']}"
    prefix = f.metadata["prefix"]
    if not f.name.startswith(prefix):
        raise TypeError(f"field {f.name} does not start with its prefix {prefix!r}")
    return f"{section}.{f.name.removeprefix(prefix)}"


def _lookup(cfg: Mapping[str, Any], dotted: str) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        node = node[part]
    return node


def from_config(cls: type[T], cfg: Mapping[str, Any], **runtime: Any) -> T:
    """An instance of the dataclass `cls` from the resolved config `cfg` (every schema field, nested
    dataclasses alike) and the run-time fields in `runtime`."""
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]  # (T is any dataclass; typing has no bound for it)
        key = schema_key(f)
        if key is not None:
            values[f.name] = _lookup(cfg, key)
        elif f.metadata.get("nested"):
            factory = f.default_factory
            assert factory is not dataclasses.MISSING
            values[f.name] = from_config(type(factory()), cfg)
    unknown = set(runtime) - {f.name for f in dataclasses.fields(cls)} - set(values)  # type: ignore[arg-type]  # (as above)
    if unknown:
        raise TypeError(f"{cls.__name__}: {', '.join(sorted(unknown))} are not run-time fields")
    return cls(**values, **runtime)


def schema_fields(cls: type[Any], where: str = "") -> dict[str, tuple[str, Any]]:
    """{attribute path: (schema key, default)} of every schema field of `cls`, nested ones included."""
    out: dict[str, tuple[str, Any]] = {}
    for f in dataclasses.fields(cls):
        key = schema_key(f)
        if key is not None:
            out[where + f.name] = (key, f.default)
        elif f.metadata.get("nested"):
            factory = f.default_factory
            assert factory is not dataclasses.MISSING
            out.update(schema_fields(type(factory()), f"{where}{f.name}."))
    return out
