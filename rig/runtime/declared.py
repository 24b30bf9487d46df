"""The node's checks of what a service does against what it declared (protocol.interface)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from protocol.interface import ANY_TOPIC, Input, ServiceInterface, UndeclaredTopic, applies


def check_output(decl: ServiceInterface, cfg: Mapping[str, Any], key: str) -> None:
    """Raise UndeclaredTopic unless `decl` declares `key` as an output in this configuration."""
    for o in decl.outputs:
        if o.topic in (key, ANY_TOPIC):
            if o.when is not None and not applies(o.when, cfg):
                raise UndeclaredTopic(f"{decl.name} publishes {key}, which it declares only when "
                                      f"{o.when[0]} = {o.when[1]!r}")
            return
    raise UndeclaredTopic(f"{decl.name} publishes {key}, which its interface ({decl.node}) does not declare; "
                          f"declared outputs: {', '.join(o.topic for o in decl.outputs) or 'none'}")


def check_input(decl: ServiceInterface, cfg: Mapping[str, Any], key: str, own_check: bool) -> Input:
    """The declared input `key` (raise UndeclaredTopic if it is not declared in this configuration, or
    if `own_check` (a validate= in setup) does not match its declared validation)."""
    i = decl.input(key)
    if i is None or i.raw:
        raise UndeclaredTopic(f"{decl.name} subscribes to {key}, which its interface ({decl.node}) does not "
                              f"declare; declared inputs: {', '.join(x.topic for x in decl.inputs) or 'none'}")
    if i.when is not None and not applies(i.when, cfg):
        raise UndeclaredTopic(f"{decl.name} subscribes to {key}, which it declares only when "
                              f"{i.when[0]} = {i.when[1]!r}")
    declared_own = i.validation == "standard+own"
    if declared_own != own_check:
        raise UndeclaredTopic(f"{decl.name}: {key} declares validation {i.validation!r}, so setup() "
                              + ("must pass its own check (validate=)" if declared_own else
                                 "may not pass validate= (declare \"standard+own\")"))
    return i


def ad_hoc(name: str, *, inputs: tuple[str, ...] = (), outputs: tuple[str, ...] = (),
           timers: dict[str, float] | None = None, reactive: tuple[str, ...] = (),
           own_check: tuple[str, ...] = ()) -> ServiceInterface:
    """An interface for a node that is not a registered service (a bench's or a test's): it is held to
    what it declares like any service."""
    from protocol.interface import Output, Timer

    return ServiceInterface(
        name=name, node="(ad hoc)", summary="an ad hoc node",
        inputs=tuple(Input(k, reactive=k in reactive, validation="standard+own" if k in own_check else "standard")
                     for k in inputs),
        outputs=tuple(Output(k) for k in outputs),
        timers=tuple(Timer(n, r) for n, r in (timers or {}).items()), lockstep=99)


def declared_outputs(decl: ServiceInterface, cfg: Mapping[str, Any]) -> list[str]:
    """The concrete topics `decl` publishes in this configuration (what the ROS 2 graph shows)."""
    return [o.topic for o in decl.outputs if o.topic != ANY_TOPIC and "*" not in o.topic
            and (o.when is None or applies(o.when, cfg))]


def raw_inputs(decl: ServiceInterface, cfg: Mapping[str, Any]) -> list[str]:
    """The table's topics that `decl` reads off the bus itself in this configuration (raw inputs, a key
    expression for the recorder): its subscriptions on the ROS 2 graph."""
    from protocol.topics import TOPICS
    from rig.runtime.transport import key_matches

    patterns = [i.topic for i in decl.inputs if i.raw and (i.when is None or applies(i.when, cfg))]
    return [t.key for t in TOPICS if "*" not in t.key and any(key_matches(p, t.key) for p in patterns)]
