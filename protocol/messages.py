"""One dataclass per message type: the static classes of protocol/message_classes.py (generated from
protocol/msg by protocol/generate.py and checked in), and make_classes() for types defined at run time.

Classes are exported by short name (`from protocol.messages import Imu`) and by
`message_class("sensor_msgs/msg/Imu")`. Each carries `__msgtype__` (full name), `__msgdef__`
(its MessageDef), `__msgdeps__` (classes of the message types its fields use) and its constants.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, cast

from protocol import definitions
from protocol.definitions import FIXED, FieldDef, MessageDef
from protocol.message_classes import *  # noqa: F403  (the static classes, by short name)
from protocol.message_classes import CLASSES as _STATIC
from protocol.message_classes import __all__ as _STATIC_NAMES

_SCALAR_TYPES: dict[str, type[Any]] = {"bool": bool, "float32": float, "float64": float, "string": str}
_ZERO: dict[type, object] = {bool: False, int: 0, float: 0.0, str: ""}


def _python_type(fd: FieldDef) -> type[Any]:
    return _SCALAR_TYPES.get(fd.type, int)


def _field_spec(fd: FieldDef, classes: Mapping[str, type[Any]]) -> tuple[Any, Any]:
    """Annotation and dataclasses.field() with the default of one .msg field."""
    if fd.is_message:
        cls = classes[fd.type]
        if fd.array is None:
            return cls, dataclasses.field(default_factory=cls)
        if fd.array == FIXED:
            n = fd.fixed_size

            def fixed_factory(cls: type[Any] = cls, n: int = n) -> tuple[Any, ...]:
                return tuple(cls() for _ in range(n))

            return tuple, dataclasses.field(default_factory=fixed_factory)
        return list, dataclasses.field(default_factory=list)
    ptype = _python_type(fd)
    if fd.array is None:
        default = _ZERO[ptype] if fd.default is None else fd.default
        return ptype, dataclasses.field(default=default)
    values = cast(tuple[Any, ...], fd.default) if fd.default is not None else ()
    if fd.array == FIXED and fd.default is None:
        values = (_ZERO[ptype],) * fd.fixed_size
    if fd.is_bytes:
        return bytes, dataclasses.field(default=bytes(values))
    if fd.array == FIXED:
        return tuple, dataclasses.field(default=values)

    def factory(v: tuple[Any, ...] = values) -> list[Any]:
        return list(v)

    return list, dataclasses.field(default_factory=factory)


def _make_class(mdef: MessageDef, classes: Mapping[str, type[Any]]) -> type[Any]:
    namespace: dict[str, object] = {c.name: c.value for c in mdef.constants}
    clash = {f.name for f in mdef.fields} & namespace.keys()
    if clash:
        raise ValueError(f"{mdef.name}: constants clash with fields: {sorted(clash)}")
    namespace.update(
        __msgtype__=mdef.name,
        __msgdef__=mdef,
        __msgdeps__={dep: classes[dep] for dep in mdef.dependencies},
        __doc__=f"{mdef.name}\n\n{mdef.text}",
        __module__=__name__,
    )
    specs = [(f.name, *_field_spec(f, classes)) for f in mdef.fields]
    return dataclasses.make_dataclass(mdef.short_name, specs, namespace=namespace, slots=True)


def make_classes(
    defs: Mapping[str, MessageDef], known: Mapping[str, type[Any]] | None = None
) -> dict[str, type[Any]]:
    """Generate classes for `defs` (by full name); nested types missing from `defs` come from
    `known` (default: the packaged classes)."""
    classes: dict[str, type[Any]] = dict(_CLASSES if known is None else known)
    made: dict[str, type[Any]] = {}

    def build(name: str) -> type[Any]:
        if name in made:
            return made[name]
        if name not in defs:
            return classes[name]
        mdef = defs[name]
        for dep in mdef.dependencies:
            classes[dep] = build(dep)
        made[name] = classes[name] = _make_class(mdef, classes)
        return made[name]

    for name in defs:
        build(name)
    return made


_CLASSES: dict[str, type[Any]] = dict(_STATIC)
_BY_NAME: dict[str, type[Any]] = {}
for _name, _cls in _CLASSES.items():
    _BY_NAME[_name] = _BY_NAME[definitions.ros1_name(_name)] = _cls


def message_class(type_name: str) -> type[Any]:
    """Class of "pkg/msg/Type" or "pkg/Type"."""
    try:
        return _BY_NAME[type_name]
    except KeyError:
        raise KeyError(f"unknown message type {type_name!r}") from None


def short_names(classes: Mapping[str, type[Any]]) -> dict[str, type[Any]]:
    """Classes by short name; raises ImportError when two types share one."""
    names: dict[str, type[Any]] = {}
    for full, cls in classes.items():
        short = cls.__name__
        if short in names:
            raise ImportError(
                f"message short name {short!r} is used by {names[short].__msgtype__} and {full}"
            )
        names[short] = cls
    return names


__all__ = ["make_classes", "message_class", "short_names", *_STATIC_NAMES]
