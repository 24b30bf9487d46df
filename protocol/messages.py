"""One dataclass per message type, generated at import from protocol.definitions.

Classes are exported by short name (`from protocol.messages import Imu`) and by
`message_class("sensor_msgs/msg/Imu")`. Each carries `__msgtype__` (full name), `__msgdef__`
(its MessageDef), `__msgdeps__` (classes of the message types its fields use) and its constants.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from protocol import definitions
from protocol.definitions import FIXED, FieldDef, MessageDef

_SCALAR_TYPES: dict[str, type] = {"bool": bool, "float32": float, "float64": float, "string": str}
_ZERO: dict[type, object] = {bool: False, int: 0, float: 0.0, str: ""}


def _python_type(fd: FieldDef) -> type:
    return _SCALAR_TYPES.get(fd.type, int)


def _field_spec(fd: FieldDef, classes: Mapping[str, type]) -> tuple[Any, dataclasses.Field]:
    """Annotation and dataclasses.field() with the default of one .msg field."""
    if fd.is_message:
        cls = classes[fd.type]
        if fd.array is None:
            return cls, dataclasses.field(default_factory=cls)
        if fd.array == FIXED:
            n = fd.size

            def fixed_factory(cls: type = cls, n: int = n) -> tuple:
                return tuple(cls() for _ in range(n))

            return tuple, dataclasses.field(default_factory=fixed_factory)
        return list, dataclasses.field(default_factory=list)
    ptype = _python_type(fd)
    if fd.array is None:
        default = _ZERO[ptype] if fd.default is None else fd.default
        return ptype, dataclasses.field(default=default)
    values: tuple = fd.default if fd.default is not None else ()
    if fd.array == FIXED and fd.default is None:
        values = (_ZERO[ptype],) * fd.size
    if fd.is_bytes:
        return bytes, dataclasses.field(default=bytes(values))
    if fd.array == FIXED:
        return tuple, dataclasses.field(default=values)
    factory: Callable[[], list] = (lambda v=values: list(v)) if values else list
    return list, dataclasses.field(default_factory=factory)


def _make_class(mdef: MessageDef, classes: Mapping[str, type]) -> type:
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
    defs: Mapping[str, MessageDef], known: Mapping[str, type] | None = None
) -> dict[str, type]:
    """Generate classes for `defs` (by full name); nested types missing from `defs` come from
    `known` (default: the packaged classes)."""
    classes: dict[str, type] = dict(_CLASSES if known is None else known)
    made: dict[str, type] = {}

    def build(name: str) -> type:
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


_CLASSES: dict[str, type] = {}
_CLASSES.update(make_classes(definitions.registry(), known={}))
_BY_NAME: dict[str, type] = {}
for _name, _cls in _CLASSES.items():
    _BY_NAME[_name] = _BY_NAME[definitions.ros1_name(_name)] = _cls


def message_class(type_name: str) -> type:
    """Class of "pkg/msg/Type" or "pkg/Type"."""
    try:
        return _BY_NAME[type_name]
    except KeyError:
        raise KeyError(f"unknown message type {type_name!r}") from None


def short_names(classes: Mapping[str, type]) -> dict[str, type]:
    """Classes by short name; raises ImportError when two types share one."""
    names: dict[str, type] = {}
    for full, cls in classes.items():
        short = cls.__name__
        if short in names:
            raise ImportError(
                f"message short name {short!r} is used by {names[short].__msgtype__} and {full}"
            )
        names[short] = cls
    return names


def _export() -> list[str]:
    names = short_names(_CLASSES)
    for short, cls in names.items():
        if short in globals():
            raise ImportError(f"message short name {short!r} shadows protocol.messages.{short}")
        globals()[short] = cls
    return sorted(names)


__all__ = ["make_classes", "message_class", "short_names", *_export()]
