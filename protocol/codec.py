"""CDR payloads of the protocol messages, byte for byte as ROS 2 (rmw) writes them.

Layout: encapsulation header 00 01 00 00 (plain CDR, little endian), then XCDR1: every primitive
aligned to its size relative to the first byte after the header, bool as one byte, strings as
uint32 length (with NUL) + utf-8 + NUL, sequences as uint32 count + elements (an empty sequence
adds no alignment), fixed arrays without count, nested structs inline.

Speed comes from generating one encoder and one decoder function per message type (Python source,
rendered into protocol/codec_generated.py by `python -m protocol.generate`; compiled here only when
that file is not current with the definitions): nested messages are flattened into the parent,
runs of primitives become one precompiled struct.Struct, and where the offset is only known at run
time (after a string or a sequence) the run's struct is picked from precompiled variants by the
offset's low bits.
Encoders join a tuple/list of parts (measured faster than growing a bytearray: one copy of large
byte fields instead of two); decoders unpack_from the payload and build the dataclasses last.
"""

from __future__ import annotations

import linecache
import struct
from collections.abc import Callable
from typing import Any, NamedTuple, cast

from protocol import definitions
from protocol.definitions import FIXED, INT_RANGES, PRIMITIVES, FieldDef
from protocol.messages import message_class

__all__ = ["HEADER", "DecodeError", "EncodeError", "decode", "decoder", "encode", "encoder"]

HEADER = b"\x00\x01\x00\x00"  # CDR_LE, options 0
_HEADER_LE16 = 0x0100  # the first two header bytes read as '<H'


class EncodeError(ValueError):
    """A message value cannot be represented (wrong type, out of range, wrong length)."""


class DecodeError(ValueError):
    """A payload is not a valid CDR encoding of the requested type."""


class _Invalid(Exception):
    """Raised by generated encoders; the slow checker then finds the offending field."""


# --- run-time helpers used by generated code -----------------------------------------------------


def _as_bytes(value: Any) -> bytes | memoryview:
    """bytes-like (bytearray, memoryview, numpy array, list of ints) -> something b"".join takes."""
    if isinstance(value, (list, tuple)):
        return bytes(value)
    if isinstance(value, (str, int)):  # bytes(5) would silently give 5 zero bytes
        raise TypeError(f"expected bytes-like, got {type(value).__name__}")
    view = memoryview(value)
    if view.c_contiguous:
        try:
            return view.cast("B")
        except TypeError:
            pass
    return view.tobytes()


def _pack_seq(code: str, values: Any, pad: int) -> bytes:
    n = len(values)
    if not n:
        return b""
    return struct.pack(f"<{pad}x{n}{code}", *values)


def _unpack_seq(code: str, size: int, n: int, buf: bytes, pos: int) -> list[Any]:
    if pos + n * size > len(buf):
        raise DecodeError(f"sequence of {n} elements runs past the end of the payload")
    return list(struct.unpack_from(f"<{n}{code}", buf, pos))


def _input_bytes(data: Any) -> bytes:
    if isinstance(data, int):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    return bytes(data)


# --- slow path: locate the field an encoder choked on ----------------------------------------------


def _check_scalar(value: Any, fd: FieldDef, deps: dict[str, type[Any]], path: str) -> str | None:
    if fd.is_message:
        return _check_message(value, deps[fd.type], path)
    if fd.type == "string":
        if not isinstance(value, str):
            return f"{path}: expected str, got {type(value).__name__}"
        try:
            size = len(value.encode())
        except UnicodeEncodeError as exc:
            return f"{path}: not encodable as utf-8 ({exc.reason})"
        if fd.string_bound is not None and size > fd.string_bound:
            return f"{path}: string longer than its bound {fd.string_bound}"
        return None
    try:
        struct.pack("<" + PRIMITIVES[fd.type][0], value)
    except (struct.error, OverflowError, TypeError) as exc:
        if fd.type in INT_RANGES and isinstance(value, int):
            lo, hi = INT_RANGES[fd.type]
            return f"{path}: {value} out of range for {fd.type} [{lo}, {hi}]"
        return f"{path}: cannot encode {value!r} as {fd.type} ({exc})"
    return None


def _check_length(n: int, fd: FieldDef, path: str) -> str | None:
    if fd.array == FIXED and n != fd.size:
        return f"{path}: expected {fd.size} elements, got {n}"
    if fd.array != FIXED and fd.size is not None and n > fd.size:
        return f"{path}: {n} elements exceed the bound {fd.size}"
    if n > 0xFFFFFFFF:
        return f"{path}: too long for CDR"
    return None


def _check_field(value: Any, fd: FieldDef, deps: dict[str, type[Any]], path: str) -> str | None:
    if fd.array is None:
        return _check_scalar(value, fd, deps, path)
    if fd.is_bytes:
        try:
            data = _as_bytes(value)
        except (TypeError, ValueError) as exc:
            return f"{path}: expected bytes-like ({exc})"
        return _check_length(len(data), fd, path)
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
        return f"{path}: expected a sequence, got {type(value).__name__}"
    if error := _check_length(len(value), fd, path):
        return error
    for i, item in enumerate(value):
        if error := _check_scalar(item, fd, deps, f"{path}[{i}]"):
            return error
    return None


def _check_message(obj: Any, cls: type[Any], path: str) -> str | None:
    mdef = cls.__msgdef__
    if not isinstance(obj, cls) and not all(hasattr(obj, f.name) for f in mdef.fields):
        return f"{path or 'message'}: expected {cls.__name__}, got {type(obj).__name__}"
    for fd in mdef.fields:
        sub = f"{path}.{fd.name}" if path else fd.name
        if error := _check_field(getattr(obj, fd.name), fd, cls.__msgdeps__, sub):
            return error
    return None


def _fail(cls: type[Any], msg: Any, exc: Exception) -> None:
    error = _check_message(msg, cls, "")
    raise EncodeError(error or f"cannot encode {cls.__msgtype__}: {exc!r}") from exc


# --- code generation ---------------------------------------------------------------------------


class _Item(NamedTuple):
    fmt: str  # struct code(s) without padding: "d", "9d", "4s", "x"
    align: int
    size: int
    nvals: int  # values it unpacks to
    many: bool = False  # a fixed array: its values form a tuple


_U32 = _Item("I", 4, 4, 1)
_PAD1 = _Item("x", 1, 1, 0)


def _layout(items: list[_Item], start: int) -> tuple[str, int]:
    """struct format (explicit padding) of `items` starting at relative offset `start`, and size."""
    fmt, pos = [], start
    for item in items:
        pad = -pos % item.align
        if pad:
            fmt.append(f"{pad}x")
        fmt.append(item.fmt)
        pos += pad + item.size
    return "".join(fmt), pos - start


def _meet(a: tuple[int, int], b: tuple[int, int]) -> tuple[int, int]:
    """Strongest `offset = r (mod m)` that holds in both states."""
    for m in (8, 4, 2, 1):
        if m <= a[0] and m <= b[0] and a[1] % m == b[1] % m:
            return m, a[1] % m
    return 1, 0


class _Ref:
    """A decoded value, known once its run has been flushed."""

    __slots__ = ("expr",)

    def __init__(self) -> None:
        self.expr = ""

    def __str__(self) -> str:
        return self.expr


class _Gen:
    """Shared state: emitted lines, namespace of constants, pending run of primitives, and what is
    statically known of the current relative offset: offset = r (mod m)."""

    def __init__(self, ns: dict[str, object]) -> None:
        self.lines: list[str] = []
        self.indent = 2
        self.ns = ns
        self.counter = 0
        self.items: list[_Item] = []
        self.m, self.r = 8, 0
        self.header = True

    def var(self, prefix: str) -> str:
        self.counter += 1
        return f"{prefix}{self.counter}"

    def const(self, value: object, prefix: str) -> str:
        name = self.var(prefix)
        self.ns[name] = value
        return name

    def emit(self, line: str) -> None:
        self.lines.append("    " * self.indent + line)

    def plan(self) -> tuple[str, int] | tuple[list[tuple[str, int]], int, int]:
        """Static (fmt, size), or variants ([(fmt, size)] by offset & (A-1), A, end offset mod A)."""
        align = max((item.align for item in self.items), default=1)
        if align <= self.m:
            return _layout(self.items, self.r)
        table = [_layout(self.items, k) for k in range(align)]
        ends = {(k + size) % align for k, (_, size) in enumerate(table)}
        assert len(ends) == 1
        return table, align, ends.pop()


class _EncGen(_Gen):
    """Offsets only matter mod 8 here: `pos` is a run-time expression (None: offset = r mod 8)."""

    def __init__(self, ns: dict[str, object]) -> None:
        super().__init__(ns)
        self.args: list[str] = []
        self.stars: list[tuple[str, int]] = []
        self.parts: list[str] = []
        self.have_list = False
        self.pos: str | None = None
        self.d = 0
        self.nul = False

    def cur(self) -> str:
        if self.pos is None:
            return str(self.d)
        return f"{self.pos} + {self.d}" if self.d else self.pos

    def local(self, expr: str) -> str:
        name = self.var("x")
        self.emit(f"{name} = {expr}")
        return name

    def add(self, item: _Item, arg: str | None = None) -> None:
        if self.nul:
            self.items.append(_PAD1)
            self.nul = False
        self.items.append(item)
        if arg is not None:
            self.args.append(arg)

    def add_fixed(self, item: _Item, var: str, n: int) -> None:
        self.add(item, f"*{var}")
        self.stars.append((var, n))

    def flush(self) -> None:
        if self.nul:
            self.items.append(_PAD1)
            self.nul = False
        if not self.items and not self.header:
            return
        # struct checks the total count of a run's values: all star arguments but one need a check
        for var, n in self.stars[:-1]:
            self.emit(f"if len({var}) != {n}: raise _Invalid")
        plan = self.plan()
        args = ", ".join((["256"] if self.header else []) + self.args)
        if len(plan) == 2:
            fmt, size = plan
            fmt = "<" + ("I" if self.header else "") + fmt
            if args:
                self.parts.append(f"{self.const(struct.Struct(fmt), 'S')}.pack({args})")
            else:
                self.parts.append(self.const(struct.pack(fmt), "B"))
            if self.pos is None:
                self.d = (self.d + size) % 8
                self.r = self.d
            else:
                self.d += size
                self.r = (self.r + size) % self.m
        else:
            table, align, end = plan
            assert self.pos is not None and not self.header
            # index by pos & (align-1): rotate the table by the static part of the offset
            rotated = tuple(struct.Struct("<" + table[(j + self.d) % align][0]) for j in range(align))
            variants = self.const(rotated, "V")
            key = f"({self.pos}) & {align - 1}" if " " in self.pos else f"{self.pos} & {align - 1}"
            if align == 8:
                self.parts.append(f"{variants}[{key}].pack({args})")
                self.pos, self.d = None, end
            else:
                if " " in self.pos:  # used twice: evaluate once
                    self.pos = self.local(self.pos)
                    key = f"{self.pos} & {align - 1}"
                chosen = self.var("s")
                self.emit(f"{chosen} = {variants}[{key}]")
                self.parts.append(f"{chosen}.pack({args})")
                self.pos = f"{self.pos} + {chosen}.size"
            self.m, self.r = align, end
        self.items, self.args, self.stars, self.header = [], [], [], False

    def part(self, expr: str) -> None:
        self.parts.append(expr)

    def flush_parts(self) -> None:
        if not self.parts:
            return
        if not self.have_list:
            self.emit(f"P = [{', '.join(self.parts)}]")
            self.have_list = True
        elif len(self.parts) == 1:
            self.emit(f"P.append({self.parts[0]})")
        else:
            self.emit(f"P += ({', '.join(self.parts)},)")
        self.parts = []

    def settle(self, known: tuple[int, int]) -> None:
        """Set what is known of the offset; known mod 8 makes the run-time part unnecessary."""
        self.m, self.r = known
        if self.m == 8:
            self.pos, self.d = None, self.r

    def advance(self, term: str) -> None:
        """The offset grew by a run-time amount (kept as an expression until it is needed)."""
        self.pos = term if self.pos is None else f"{self.pos} + {term}"
        self.m, self.r = 1, 0

    def string(self, expr: str, bound: int | None) -> None:
        data, size = self.var("f"), self.var("n")
        self.emit(f"{data} = {expr}.encode()")
        self.emit(f"{size} = len({data})")
        if bound is not None:
            self.emit(f"if {size} > {bound}: raise _Invalid")
        self.add(_U32, f"{size} + 1")
        self.flush()
        self.part(data)
        self.advance(size)
        self.nul = True

    def begin_loop(self, iterable: str) -> tuple[str, str, tuple[int, int]]:
        self.flush()
        self.flush_parts()
        carried = self.var("o")
        self.emit(f"{carried} = {self.cur()}")
        before = (self.m, self.r)
        elem = self.var("e")
        self.emit(f"for {elem} in {iterable}:")
        self.indent += 1
        self.pos, self.d, self.m, self.r = carried, 0, 1, 0
        return elem, carried, before

    def end_loop(self, carried: str, before: tuple[int, int]) -> None:
        self.flush()
        self.flush_parts()
        self.emit(f"{carried} = {self.cur()}")
        self.indent -= 1
        self.pos, self.d = carried, 0
        self.settle(_meet(before, (self.m, self.r)))

    def finish(self) -> None:
        self.flush()
        if self.have_list:
            self.flush_parts()
            self.emit('return b"".join(P)')
        elif len(self.parts) == 1:
            self.emit(f"return {self.parts[0]}")
        else:
            self.emit(f"return b\"\".join(({', '.join(self.parts)}))")


def _enc_message(g: _EncGen, cls: type[Any], obj: str) -> None:
    mdef = cls.__msgdef__
    if not mdef.fields:  # ROS adds `uint8 structure_needs_at_least_one_member`
        g.add(_PAD1)
    for fd in mdef.fields:
        _enc_field(g, fd, f"{obj}.{fd.name}", cls.__msgdeps__)


def _enc_field(g: _EncGen, fd: FieldDef, expr: str, deps: dict[str, type[Any]]) -> None:
    if fd.array is None:
        if fd.is_message:
            _enc_message(g, deps[fd.type], g.local(expr))
        elif fd.type == "string":
            g.string(expr, fd.string_bound)
        else:
            code, size = PRIMITIVES[fd.type]
            g.add(_Item(code, size, size, 1), expr)
        return
    value = g.local(expr)
    if fd.is_bytes:
        if fd.array == FIXED:
            g.emit(f"if {value}.__class__ is not bytes: {value} = bytes(_as_bytes({value}))")
            g.emit(f"if len({value}) != {fd.size}: raise _Invalid")
            g.add(_Item(f"{fd.fixed_size}s", 1, fd.fixed_size, 1), value)
            return
        g.emit(f"if {value}.__class__ is not bytes: {value} = _as_bytes({value})")
    if fd.array == FIXED and fd.type in PRIMITIVES:
        code, size = PRIMITIVES[fd.type]
        g.add_fixed(_Item(f"{fd.fixed_size}{code}", size, size * fd.fixed_size, fd.fixed_size), value, fd.fixed_size)
        return
    if fd.type == "string":  # a str would pass as a sequence of 1-character strings
        g.emit(f"if {value}.__class__ is str: raise _Invalid")
    if fd.array == FIXED:
        g.emit(f"if len({value}) != {fd.size}: raise _Invalid")
    else:
        count = g.var("n")
        g.emit(f"{count} = len({value})")
        if fd.size is not None:
            g.emit(f"if {count} > {fd.size}: raise _Invalid")
        g.add(_U32, count)
        if fd.type in PRIMITIVES:
            g.flush()
            if fd.is_bytes:
                g.part(value)
                g.advance(count)
                return
            code, size = PRIMITIVES[fd.type]
            before = (g.m, g.r)
            # after the count the offset is 0 mod 4: only 8-byte elements may need padding
            pad = str(-g.r % size) if size <= g.m else f"-({g.cur()}) & 7"
            chunk = g.var("c")
            g.emit(f"{chunk} = _pack_seq({code!r}, {value}, {pad})")
            g.part(chunk)
            g.advance(f"len({chunk})")
            g.settle(_meet(before, (size, 0)))
            return
    elem, carried, before = g.begin_loop(value)
    if fd.type == "string":
        g.string(elem, fd.string_bound)
    else:
        _enc_message(g, deps[fd.type], elem)
    g.end_loop(carried, before)


class _DecGen(_Gen):
    """`pos` is None (absolute offset = d) or "p" (absolute offset = p + d)."""

    def __init__(self, ns: dict[str, object]) -> None:
        super().__init__(ns)
        self.refs: list[tuple[_Ref, _Item]] = []
        self.pos: str | None = None
        self.d = 0  # the header run sets it past the header

    def at(self) -> str:
        if self.pos is None:
            return str(self.d)
        return f"p + {self.d}" if self.d else "p"

    def add(self, item: _Item) -> _Ref:
        ref = _Ref()
        self.items.append(item)
        self.refs.append((ref, item))
        return ref

    def materialize(self) -> None:
        self.flush()
        if self.pos is None or self.d:
            self.emit(f"p = {self.at()}")
        self.pos, self.d = "p", 0

    def flush(self) -> None:
        if not self.items and not self.header:
            return
        plan = self.plan()
        values: list[tuple[_Ref, _Item]] = [(ref, item) for ref, item in self.refs if item.nvals]
        header = self.header
        tup = self.var("t")
        if header:
            values.insert(0, (_Ref(), _U32))
        if len(plan) == 2:
            fmt, size = plan
            st = struct.Struct("<" + ("H2x" if header else "") + fmt)
            target = self.const(st, "S")
            offset = "0" if header else self.at()
            if not values:
                self.emit(f"if {offset} + {size} > L: raise _DecodeError('truncated payload')")
            else:
                lhs = f"{tup}," if len(values) == 1 else tup
                self.emit(f"{lhs} = {target}.unpack_from(b, {offset})")
            self.d += st.size
            self.r = (self.r + size) % self.m
        else:
            table, align, end = plan
            assert self.pos is not None and not header
            rotated = tuple(
                struct.Struct("<" + table[(j + self.d - 4) % align][0]) for j in range(align)
            )
            chosen = self.var("s")
            self.emit(f"{chosen} = {self.const(rotated, 'V')}[p & {align - 1}]")
            lhs = f"{tup}," if len(values) == 1 else tup
            self.emit(f"{lhs} = {chosen}.unpack_from(b, {self.at()})")
            self.emit(f"p = {self.at()} + {chosen}.size")
            self.d = 0
            self.m, self.r = align, end
        index = 0
        for ref, item in values:
            if item.many:
                ref.expr = f"{tup}[{index}:{index + item.nvals}]"
            elif len(values) == 1:
                ref.expr = tup
            else:
                ref.expr = f"{tup}[{index}]"
            index += item.nvals
        if header:
            self.emit(f"if {values[0][0]} != {_HEADER_LE16}: raise _DecodeError('not a CDR_LE payload')")
        self.items, self.refs, self.header = [], [], False

    def count(self, bound: int | None) -> str:
        ref = self.add(_U32)
        self.flush()
        n = self.var("n")
        self.emit(f"{n} = {ref}")
        if bound is not None:
            self.emit(f"if {n} > {bound}: raise _DecodeError('sequence longer than its bound')")
        return n

    def string(self, bound: int | None) -> str:
        n = self.count(None if bound is None else bound + 1)
        s = self.var("s")
        self.emit(f"p = {self.at()} + {n}")
        self.emit(f"if {n}:")
        self.emit("    if b[p - 1]: raise _DecodeError('string without NUL terminator')")
        self.emit(f"    {s} = b[p - {n}:p - 1].decode()")
        self.emit("else:")
        self.emit(f"    {s} = ''")
        self.pos, self.d, self.m, self.r = "p", 0, 1, 0
        return s


def _dec_message(g: _DecGen, cls: type[Any]) -> str | _Ref | list[Any]:
    """Returns a constructor tree: [class constant, args...]."""
    mdef = cls.__msgdef__
    if not mdef.fields:
        g.add(_PAD1)
    deps = cls.__msgdeps__
    return [g.const(cls, "K"), *(_dec_field(g, fd, deps) for fd in mdef.fields)]


def _render(tree: str | _Ref | list[Any]) -> str:
    if isinstance(tree, list):
        return f"{tree[0]}({', '.join(_render(arg) for arg in tree[1:])})"
    return str(tree)


def _dec_field(g: _DecGen, fd: FieldDef, deps: dict[str, type[Any]]) -> str | _Ref | list[Any]:
    if fd.array is None:
        if fd.is_message:
            return _dec_message(g, deps[fd.type])
        if fd.type == "string":
            return g.string(fd.string_bound)
        code, size = PRIMITIVES[fd.type]
        return g.add(_Item(code, size, size, 1))
    if fd.array == FIXED and fd.is_bytes:
        return g.add(_Item(f"{fd.fixed_size}s", 1, fd.fixed_size, 1))
    if fd.array == FIXED and fd.type in PRIMITIVES:
        code, size = PRIMITIVES[fd.type]
        return g.add(_Item(f"{fd.fixed_size}{code}", size, size * fd.fixed_size, fd.fixed_size, True))
    out = g.var("v")
    if fd.array == FIXED:
        n = str(fd.size)
        before = (g.m, g.r)
        g.materialize()
    else:
        n = g.count(fd.size)
        before = (g.m, g.r)
        if fd.is_bytes:
            g.emit(f"p = {g.at()} + {n}")
            g.emit("if p > L: raise _DecodeError('byte sequence runs past the end of the payload')")
            g.emit(f"{out} = b[p - {n}:p]")
            g.pos, g.d, g.m, g.r = "p", 0, 1, 0
            return out
        if fd.type in PRIMITIVES:
            code, size = PRIMITIVES[fd.type]
            g.materialize()
            g.emit(f"if {n}:")
            if size > g.m:
                g.emit(f"    p += (4 - p) & {size - 1}")  # align the relative offset p - 4
            elif -g.r % size:
                g.emit(f"    p += {-g.r % size}")
            g.emit(f"    {out} = _unpack_seq({code!r}, {size}, {n}, b, p)")
            g.emit(f"    p += {n} * {size}")
            g.emit("else:")
            g.emit(f"    {out} = []")
            g.m, g.r = _meet(before, (size, 0))
            return out
        g.materialize()
        g.emit(f"if {n} > L - p: raise _DecodeError('sequence length beyond the payload')")
    g.emit(f"{out} = []")
    g.emit(f"for _ in range({n}):")
    g.indent += 1
    g.m, g.r = 1, 0
    if fd.type == "string":
        g.emit(f"{out}.append({g.string(fd.string_bound)})")
    else:
        tree = _dec_message(g, deps[fd.type])
        g.flush()
        g.emit(f"{out}.append({_render(tree)})")
    g.materialize()
    g.indent -= 1
    g.m, g.r = _meet(before, (g.m, g.r))
    return f"tuple({out})" if fd.array == FIXED else out


_NS_BASE: dict[str, object] = {
    "_Invalid": _Invalid,
    "_DecodeError": DecodeError,
    "_as_bytes": _as_bytes,
    "_pack_seq": _pack_seq,
    "_unpack_seq": _unpack_seq,
    "_input_bytes": _input_bytes,
    "_fail": _fail,
}


def _compile(source: str, name: str, ns: dict[str, object]) -> Callable[..., Any]:
    filename = f"<protocol.codec {name}>"
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    exec(compile(source, filename, "exec"), ns)
    return cast(Callable[..., Any], ns[name])


def _encoder_source(cls: type[Any]) -> tuple[str, str, dict[str, object]]:
    """(function name, source, its namespace) of the encoder of `cls`."""
    ns = dict(_NS_BASE, CLS=cls)
    g = _EncGen(ns)
    _enc_message(g, cls, "m")
    g.finish()
    name = f"encode_{cls.__name__}"
    source = "\n".join(
        [f"def {name}(m):", "    try:", *g.lines, "    except Exception as exc:", "        _fail(CLS, m, exc)"]
    )
    return name, source + "\n", ns


def _decoder_source(cls: type[Any]) -> tuple[str, str, dict[str, object]]:
    ns = dict(_NS_BASE)
    g = _DecGen(ns)
    tree = _dec_message(g, cls)
    g.flush()
    g.emit(f"return {_render(tree)}")
    name = f"decode_{cls.__name__}"
    source = "\n".join(
        [
            f"def {name}(b):",
            "    try:",
            "        if b.__class__ is not bytes: b = _input_bytes(b)",
            "        L = len(b)",
            *g.lines,
            "    except _DecodeError as exc:",
            f"        raise _DecodeError(f'{cls.__msgtype__}: {{exc}}') from None",
            "    except Exception as exc:",
            f"        raise _DecodeError(f'malformed {cls.__msgtype__} payload: {{exc!r}}') from exc",
        ]
    )
    return name, source + "\n", ns


def _build_encoder(cls: type[Any]) -> Callable[[Any], bytes]:
    name, source, ns = _encoder_source(cls)
    return _compile(source, name, ns)


def _build_decoder(cls: type[Any]) -> Callable[[Any], Any]:
    name, source, ns = _decoder_source(cls)
    return _compile(source, name, ns)


# --- the same functions as a module (protocol/codec_generated.py, written by protocol.generate) ----------


def _const_expr(value: object) -> str:
    if isinstance(value, struct.Struct):
        return f"_S({value.format!r})"
    if isinstance(value, tuple) and all(isinstance(v, struct.Struct) for v in value):
        return "(" + "".join(f"{_const_expr(v)}, " for v in value) + ")"
    if isinstance(value, bytes):
        return repr(value)
    if isinstance(value, type) and hasattr(value, "__msgtype__"):
        return f"_K({value.__msgtype__!r})"
    raise TypeError(f"no source for a generated codec constant {value!r}")


def _factory(fname: str, parts: tuple[str, str, dict[str, object]]) -> str:
    """A function that binds the constants of one generated function (closure cells, not module globals:
    each function's S1, K2 ... are its own) and returns it."""
    name, source, ns = parts
    lines = [f"def {fname}():"]
    lines += [f"    {k} = {_const_expr(v)}" for k, v in ns.items() if k not in _NS_BASE]
    lines += ["    " + line if line else line for line in source.rstrip("\n").split("\n")]
    lines.append(f"    return {name}")
    return "\n".join(lines)


def definitions_digest() -> str:
    """What the generated module was rendered from (every definition, parsed)."""
    import hashlib

    text = "\n".join(f"{n} {definitions.registry()[n]!r}" for n in definitions.all_types())
    return hashlib.sha256(text.encode()).hexdigest()


def render_module() -> str:
    """protocol/codec_generated.py: every encoder and decoder as static source, compiled once into the
    module's .pyc instead of at every start of every process."""
    out = [
        '"""Generated by `python -m protocol.generate` (protocol.codec renders it): the encoder and decoder',
        "of every message type, as protocol.codec would compile them at run time. Do not edit.\"\"\"",
        "",
        "# ruff: noqa",
        "# mypy: ignore-errors",
        "from struct import Struct as _S",
        "",
        "from protocol.codec import DecodeError as _DecodeError",
        "from protocol.codec import _as_bytes, _fail, _input_bytes, _Invalid, _pack_seq, _unpack_seq",
        "from protocol.messages import message_class as _K",
        "",
        f"DIGEST = {definitions_digest()!r}",
    ]
    enc, dec = [], []
    for i, type_name in enumerate(definitions.all_types()):
        cls = message_class(type_name)
        out += ["", "", _factory(f"_e{i}", _encoder_source(cls)), "", "", _factory(f"_d{i}", _decoder_source(cls))]
        enc.append(f"    {type_name!r}: _e{i}(),")
        dec.append(f"    {type_name!r}: _d{i}(),")
    out += ["", "", "ENCODERS = {", *enc, "}", "DECODERS = {", *dec, "}", ""]
    return "\n".join(out)


# --- public API ----------------------------------------------------------------------------------

_ENCODERS: dict[type, Callable[[Any], bytes]] = {}
_DECODERS: dict[type | str, Callable[[Any], Any]] = {}


def _message_type(cls_or_type_name: type[Any] | str) -> type[Any]:
    if isinstance(cls_or_type_name, str):
        return message_class(cls_or_type_name)
    if not isinstance(cls_or_type_name, type) or not hasattr(cls_or_type_name, "__msgdef__"):
        raise TypeError(f"not a message class: {cls_or_type_name!r}")
    return cls_or_type_name


def encoder(cls: type[Any]) -> Callable[[Any], bytes]:
    """The generated encoder of a message class (what encode() calls)."""
    fn = _ENCODERS.get(cls)
    if fn is None:
        if not hasattr(cls, "__msgdef__"):
            raise EncodeError(f"not a message: {cls.__name__}")
        fn = _ENCODERS[cls] = _build_encoder(cls)
    return fn


def decoder(cls_or_type_name: type[Any] | str) -> Callable[[Any], Any]:
    """The generated decoder of a message class or type name (what decode() calls)."""
    fn = _DECODERS.get(cls_or_type_name)
    if fn is None:
        cls = _message_type(cls_or_type_name)
        fn = _DECODERS.get(cls) or _build_decoder(cls)
        _DECODERS[cls] = _DECODERS[cls_or_type_name] = fn
    return fn


def encode(msg: Any) -> bytes:
    """CDR payload (with encapsulation header) of a message instance. Raises EncodeError."""
    try:
        fn = _ENCODERS[msg.__class__]
    except KeyError:
        fn = encoder(msg.__class__)
    return fn(msg)


def decode(cls_or_type_name: type[Any] | str, data: Any) -> Any:
    """Message from a CDR payload (bytes-like). Raises DecodeError for any malformed payload;
    bytes after the message (alignment padding) are ignored."""
    try:
        fn = _DECODERS[cls_or_type_name]
    except KeyError:
        fn = decoder(cls_or_type_name)
    return fn(data)


def _install_generated() -> bool:
    """The checked-in functions, when they were rendered from these definitions (else compiled here)."""
    try:
        from protocol import codec_generated as gen
    except ImportError:
        return False
    if definitions_digest() != gen.DIGEST:
        return False
    for name, fn in gen.ENCODERS.items():
        _ENCODERS[message_class(name)] = fn
    for name, fn in gen.DECODERS.items():
        _DECODERS[message_class(name)] = _DECODERS[name] = fn
    return True


STATIC = _install_generated()  # False: a .msg changed since `python -m protocol.generate`
for _name in definitions.all_types():
    encoder(message_class(_name))
    decoder(_name)
    decoder(definitions.ros1_name(_name))
