"""The static message classes (protocol/message_classes.py, checked in) are current with protocol/msg
and are the classes the .msg files define: the same fields in the same order, the same defaults and
constants, as the run-time generator (protocol.messages.make_classes) builds from the definitions."""

from __future__ import annotations

import dataclasses

from protocol import definitions, generate, messages
from protocol import message_classes as static


def test_the_checked_in_classes_are_current() -> None:
    assert generate.TARGET.read_text() == generate.render(), "run `python -m protocol.generate` (or `rig docs`)"


def test_every_type_of_protocol_msg_is_a_static_class_exported_by_protocol_messages() -> None:
    names = set(definitions.registry())
    assert set(static.CLASSES) == names
    for name, cls in static.CLASSES.items():
        assert messages.message_class(name) is cls
        assert getattr(messages, cls.__name__) is cls
        assert cls.__msgtype__ == name and cls.__msgdef__ is definitions.registry()[name]
        assert set(cls.__msgdeps__) == set(cls.__msgdef__.dependencies)
        assert all(dep is static.CLASSES[n] for n, dep in cls.__msgdeps__.items())
        assert not hasattr(cls(), "__dict__")  # slots, as before


def test_fields_defaults_and_constants_match_the_definitions() -> None:
    dynamic = messages.make_classes(definitions.registry(), known={})
    for name, cls in static.CLASSES.items():
        dyn = dynamic[name]
        assert [f.name for f in dataclasses.fields(cls)] == [f.name for f in dataclasses.fields(dyn)], name
        assert dataclasses.asdict(cls()) == dataclasses.asdict(dyn()), name
        for c in cls.__msgdef__.constants:
            assert getattr(cls, c.name) == c.value and type(getattr(cls, c.name)) is type(getattr(dyn, c.name))
        a, b = cls(), cls()
        assert a == b and a is not b
        for f in dataclasses.fields(cls):  # mutable defaults are fresh per instance
            if isinstance(getattr(a, f.name), list):
                assert getattr(a, f.name) is not getattr(b, f.name)
