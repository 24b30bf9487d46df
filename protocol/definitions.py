"""ROS 2 message definitions (.msg) of the protocol, parsed from the packaged protocol/msg tree.

Type names are ROS 2 style, "pkg/msg/Type"; every lookup also accepts "pkg/Type".
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, replace
from functools import cache
from pathlib import Path
from types import MappingProxyType

MSG_DIR = Path(__file__).parent / "msg"

# struct format character and size of each primitive; `char` is an alias of uint8 in ROS 2.
PRIMITIVES: dict[str, tuple[str, int]] = {
    "bool": ("?", 1),
    "byte": ("B", 1),
    "char": ("B", 1),
    "int8": ("b", 1),
    "uint8": ("B", 1),
    "int16": ("h", 2),
    "uint16": ("H", 2),
    "int32": ("i", 4),
    "uint32": ("I", 4),
    "int64": ("q", 8),
    "uint64": ("Q", 8),
    "float32": ("f", 4),
    "float64": ("d", 8),
}
BYTE_TYPES = frozenset({"uint8", "byte", "char"})  # arrays of these are `bytes`
INT_RANGES: dict[str, tuple[int, int]] = {
    "byte": (0, 0xFF),
    "char": (0, 0xFF),
    "int8": (-(2**7), 2**7 - 1),
    "uint8": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
}
SEPARATOR = "=" * 80

FIXED = "fixed"
SEQUENCE = "sequence"


@dataclass(frozen=True, slots=True)
class FieldDef:
    name: str
    type: str  # a primitive name, "string", or a message name "pkg/msg/Type"
    array: str | None = None  # None (scalar), FIXED or SEQUENCE
    size: int | None = None  # length of a fixed array, bound of a bounded sequence
    string_bound: int | None = None  # N of string<=N
    default: object = None  # .msg default (tuple for arrays), None when not given

    @property
    def is_message(self) -> bool:
        return "/" in self.type

    @property
    def fixed_size(self) -> int:
        """The length of a fixed array."""
        if self.size is None:
            raise ValueError(f"{self.name}: not a fixed array")
        return self.size

    @property
    def is_bytes(self) -> bool:
        """uint8/byte/char arrays, carried as `bytes`."""
        return self.array is not None and self.type in BYTE_TYPES


@dataclass(frozen=True, slots=True)
class ConstantDef:
    name: str
    type: str
    value: bool | int | float | str


@dataclass(frozen=True, slots=True)
class MessageDef:
    name: str  # "pkg/msg/Type"
    fields: tuple[FieldDef, ...]
    constants: tuple[ConstantDef, ...]
    text: str  # the .msg text as written

    @property
    def package(self) -> str:
        return self.name.split("/", 1)[0]

    @property
    def short_name(self) -> str:
        return self.name.rsplit("/", 1)[1]

    @property
    def dependencies(self) -> tuple[str, ...]:
        """Message types used by the fields, in field order, each once."""
        return tuple(dict.fromkeys(f.type for f in self.fields if f.is_message))


def full_name(type_name: str) -> str:
    """"pkg/Type" or "pkg/msg/Type" -> "pkg/msg/Type"."""
    parts = type_name.split("/")
    if len(parts) == 2 and all(parts):
        return f"{parts[0]}/msg/{parts[1]}"
    if len(parts) == 3 and parts[1] == "msg" and parts[0] and parts[2]:
        return type_name
    raise ValueError(f"not a message type name: {type_name!r}")


def ros1_name(type_name: str) -> str:
    """"pkg/msg/Type" -> "pkg/Type" (the form used after MSG: in schema texts)."""
    pkg, _, short = full_name(type_name).split("/")
    return f"{pkg}/{short}"


# --- parsing ---------------------------------------------------------------------------------

_TYPE_RE = re.compile(
    r"(?P<base>[A-Za-z][A-Za-z0-9_]*(?:/[A-Za-z][A-Za-z0-9_]*){0,2})"
    r"(?:<=(?P<sbound>\d+))?"
    r"(?:\[(?P<bounded><=)?(?P<size>\d*)\])?$"
)
_NAME_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]*$")


def _strip_comment(line: str) -> str:
    quote = ""
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
        elif ch == "#":
            return line[:i].strip()
    return line.strip()


def _resolve(base: str, package: str) -> str:
    if base in PRIMITIVES or base == "string":
        return base
    if base == "Header":
        return "std_msgs/msg/Header"
    if "/" in base:
        return full_name(base)
    return f"{package}/msg/{base}"


def _unquote(text: str) -> str:
    text = text.strip()
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'":
        return text[1:-1].replace("\\" + text[0], text[0]).replace("\\\\", "\\")
    return text


def _split_items(text: str) -> list[str]:
    items, cur, quote = [], "", ""
    for ch in text:
        if quote:
            cur += ch
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
            cur += ch
        elif ch == ",":
            items.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip() or items:
        items.append(cur.strip())
    return items


def _scalar_value(text: str, type_: str) -> bool | int | float | str:
    if type_ == "string":
        return _unquote(text)
    text = text.strip()
    if type_ == "bool":
        low = text.lower()
        if low in ("true", "1"):
            return True
        if low in ("false", "0"):
            return False
        raise ValueError(f"bad bool value {text!r}")
    if type_ in ("float32", "float64"):
        return float(text)
    try:
        value = int(text)
    except ValueError:
        value = int(text, 0)
    lo, hi = INT_RANGES[type_]
    if not lo <= value <= hi:
        raise ValueError(f"value {value} out of range for {type_}")
    return value


def _default_value(text: str, fd: FieldDef) -> object:
    if fd.is_message:
        raise ValueError("message fields cannot have default values")
    if fd.array is None:
        return _scalar_value(text, fd.type)
    text = text.strip()
    if not (text.startswith("[") and text.endswith("]")):
        raise ValueError(f"array default must be [...]: {text!r}")
    values = tuple(_scalar_value(item, fd.type) for item in _split_items(text[1:-1]))
    if fd.array == FIXED and len(values) != fd.size:
        raise ValueError(f"default has {len(values)} values, array has {fd.size}")
    if fd.array == SEQUENCE and fd.size is not None and len(values) > fd.size:
        raise ValueError(f"default has {len(values)} values, bound is {fd.size}")
    return values


def _parse_type(text: str, package: str) -> FieldDef:
    match = _TYPE_RE.match(text)
    if not match:
        raise ValueError(f"bad type {text!r}")
    if match["base"] == "wstring":
        raise ValueError("wstring is not supported")
    base = _resolve(match["base"], package)
    sbound = int(match["sbound"]) if match["sbound"] else None
    if sbound is not None and base != "string":
        raise ValueError(f"only strings can be bounded: {text!r}")
    array = size = None
    if match.group(0).endswith("]"):
        if match["bounded"]:
            if not match["size"]:
                raise ValueError(f"bad bound in {text!r}")
            array, size = SEQUENCE, int(match["size"])
        elif match["size"]:
            array, size = FIXED, int(match["size"])
        else:
            array = SEQUENCE
    if array == FIXED and size == 0:
        raise ValueError(f"zero-length array {text!r}")
    return FieldDef("", base, array, size, sbound)


def parse_msg(text: str, type_name: str) -> MessageDef:
    """Parse .msg text of message `type_name` ("pkg/msg/Type" or "pkg/Type")."""
    name = full_name(type_name)
    package = name.split("/", 1)[0]
    fields: list[FieldDef] = []
    constants: list[ConstantDef] = []
    seen: set[str] = set()
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw)
        if not line:
            continue
        try:
            type_text, *tail = line.split(None, 1)
            rest = tail[0] if tail else ""
            const = re.match(r"([A-Za-z][A-Za-z0-9_]*)\s*=(.*)$", rest)
            if const:
                fd = _parse_type(type_text, package)
                if fd.array is not None or fd.is_message:
                    raise ValueError("constants must be primitives or strings")
                member = const[1]
                constants.append(ConstantDef(member, fd.type, _scalar_value(const[2], fd.type)))
            else:
                if not rest:
                    raise ValueError("missing field name")
                member, *default = rest.split(None, 1)
                fd = replace(_parse_type(type_text, package), name=member)
                if default:
                    fd = replace(fd, default=_default_value(default[0], fd))
                fields.append(fd)
            if not _NAME_RE.match(member):
                raise ValueError(f"bad name {member!r}")
            if member in seen:
                raise ValueError(f"duplicate name {member!r}")
            seen.add(member)
        except ValueError as exc:
            raise ValueError(f"{name} line {lineno}: {exc}: {raw.strip()!r}") from None
    return MessageDef(name, tuple(fields), tuple(constants), text.rstrip())


def load_dir(path: Path) -> dict[str, MessageDef]:
    """Parse every <pkg>/<Type>.msg under `path`."""
    defs = {}
    for file in sorted(path.glob("*/*.msg")):
        mdef = parse_msg(file.read_text(encoding="utf-8"), f"{file.parent.name}/{file.stem}")
        defs[mdef.name] = mdef
    return defs


def check_closed(defs: Mapping[str, MessageDef]) -> None:
    """Raise ValueError when a definition uses an unknown type or is recursive."""
    state: dict[str, int] = {}  # 1: visiting, 2: done

    def visit(name: str, chain: tuple[str, ...]) -> None:
        if state.get(name) == 2:
            return
        if state.get(name) == 1:
            raise ValueError(f"recursive message definition: {' -> '.join((*chain, name))}")
        state[name] = 1
        for dep in defs[name].dependencies:
            if dep not in defs:
                raise ValueError(f"{name} uses unknown type {dep}")
            visit(dep, (*chain, name))
        state[name] = 2

    for name in defs:
        visit(name, ())


# --- the packaged definitions ------------------------------------------------------------------


@cache
def _registry() -> Mapping[str, MessageDef]:
    defs = load_dir(MSG_DIR)
    check_closed(defs)
    return MappingProxyType(defs)


def registry() -> Mapping[str, MessageDef]:
    """All packaged definitions by full name (read-only)."""
    return _registry()


def all_types() -> list[str]:
    """Full names ("pkg/msg/Type") of all packaged message types, sorted."""
    return sorted(_registry())


def definition(type_name: str) -> MessageDef:
    name = full_name(type_name)
    try:
        return _registry()[name]
    except KeyError:
        raise KeyError(f"unknown message type {type_name!r}") from None


def dependencies(type_name: str, defs: Mapping[str, MessageDef] | None = None) -> list[str]:
    """All message types `type_name` uses, recursively, depth first, each once."""
    defs = _registry() if defs is None else defs
    order: dict[str, None] = {}

    def visit(name: str) -> None:
        for dep in defs[name].dependencies:
            if dep not in order:
                order[dep] = None
                visit(dep)

    visit(full_name(type_name))
    return list(order)


# A bare `Header` means std_msgs/Header, but not every schema reader knows (mcap_ros2 does not).
_BARE_HEADER = re.compile(r"^(\s*)Header(?=[\s\[])", re.MULTILINE)


def schema_text(type_name: str, defs: Mapping[str, MessageDef] | None = None) -> str:
    """ros2msg schema text (as rosbag2 writes to MCAP): own text, then every dependency's."""
    defs = _registry() if defs is None else defs
    name = full_name(type_name)
    parts = [defs[name].text]
    for dep in dependencies(name, defs):
        parts.append(f"{SEPARATOR}\nMSG: {ros1_name(dep)}\n{defs[dep].text}")
    return _BARE_HEADER.sub(r"\1std_msgs/Header", "\n".join(parts)) + "\n"
