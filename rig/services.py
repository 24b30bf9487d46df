"""The registry of services: one line per service, naming the module that holds its declared interface
(`INTERFACE`, a protocol.interface.ServiceInterface). Everything else about the graph is derived from
the declarations: the config's services, the supervisor's orders, the lockstep participants, the
docs' topic tables, and what each node may publish and subscribe to.

These modules import only protocol/: reading the registry costs no numpy, OpenCV or Zenoh.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
from collections.abc import Callable, Mapping
from typing import Any

from protocol.interface import ANY_TOPIC, ServiceInterface, UndeclaredService, applies
from protocol.service_api import ServiceNode
from protocol.topics import (
    CLOCK,
    COMMAND_RESULT,
    DIAGNOSTICS,
    EVENTS,
    GROUND_COMMAND,
    LINKS,
    LOCKSTEP_ACK,
    LOCKSTEP_STEP,
)

REGISTERED: tuple[str, ...] = (
    "services.moving_deck.interface",
    "services.vehicle_plant.interface",
    "services.camera_renderer.interface",
    "services.flow_estimator.interface",
    "services.controller.interface",
    "services.ground_station.interface",
    "services.wind_gust.interface",
    "rig.record.recorder_interface",
    "rig.record.replay_interface",
)

# What the runtime itself does on every node's behalf, whatever the service declares: the operator
# commands and lockstep steps it receives, the events, answers, link states, input statistics and
# lockstep acknowledgements it publishes.
RUNTIME_INPUTS = (GROUND_COMMAND, LOCKSTEP_STEP)
RUNTIME_OUTPUTS = (EVENTS, COMMAND_RESULT, LINKS, DIAGNOSTICS, LOCKSTEP_ACK)
SUPERVISOR = "supervisor"  # the rig itself: the lockstep clock master, and the runtime's topics
SUPERVISOR_OUTPUTS = (CLOCK, LOCKSTEP_STEP)


@functools.cache
def interfaces() -> dict[str, ServiceInterface]:
    """Every registered service's declaration, by name, in registration order."""
    out: dict[str, ServiceInterface] = {}
    for path in REGISTERED:
        decl = importlib.import_module(path).INTERFACE
        if not isinstance(decl, ServiceInterface):
            raise TypeError(f"{path}.INTERFACE is not a protocol.interface.ServiceInterface")
        if decl.name in out:
            raise ValueError(f"service {decl.name!r} is declared twice ({path})")
        out[decl.name] = decl
    return out


def names() -> tuple[str, ...]:
    return tuple(interfaces())


def interface(name: str) -> ServiceInterface:
    """The declaration of a registered service. (A hardware adapter declares its own interface, beside
    its code in rig/adapters, and hands it to its node.)"""
    decls = interfaces()
    decl = decls.get(name)
    if decl is None:
        raise UndeclaredService(f"service {name!r} is not declared: register its interface in rig/services.py "
                                f"REGISTERED (declared: {', '.join(decls)})")
    return decl


def setup_function(name: str) -> Callable[[ServiceNode], object]:
    """The service's `setup(node)` (node: what protocol.service_api.ServiceNode names)."""
    module = importlib.import_module(interface(name).node)
    setup: Callable[[ServiceNode], object] = module.setup
    return setup


def needed(cfg: Mapping[str, Any], name: str) -> bool:
    """Whether the rig starts this service (enabled, and useful in this configuration)."""
    decl = interface(name)
    if not cfg["services"][name]["enabled"]:
        return False
    if decl.needed is not None and not decl.needed(cfg):
        return False
    return importlib.util.find_spec(decl.node.rsplit(".", 1)[0]) is not None


def lockstep_order(cfg: Mapping[str, Any] | None = None) -> list[str]:
    """The lockstep participants in causal order (producers first); with `cfg`, those it starts."""
    decls = [d for d in interfaces().values() if d.lockstep is not None]
    order = [d.name for d in sorted(decls, key=lambda d: (d.lockstep, d.name))]
    return order if cfg is None else [n for n in order if needed(cfg, n)]


def steps_in_lockstep(name: str) -> bool:
    return interface(name).lockstep is not None


def stop_order(names_: list[str] | tuple[str, ...]) -> list[str]:
    """`names_` in the order the supervisor stops them."""
    return sorted(names_, key=lambda n: (interface(n).stop_rank, n) if n in interfaces() else (0, n))


def standby_order(names_: list[str] | tuple[str, ...]) -> list[str]:
    return sorted(names_, key=lambda n: (interface(n).standby_rank, n))


def _matches(key: str, patterns: tuple[str, ...]) -> bool:
    """`key` is one of `patterns`, or falls under one ending in a one-chunk wildcard `/*`."""
    return key in patterns or any(p.endswith("/*") and key.startswith(p[:-1]) for p in patterns)


def is_runtime_topic(key: str) -> bool:
    return _matches(key, (*RUNTIME_OUTPUTS, *RUNTIME_INPUTS))


@functools.cache
def publishers_of(key: str) -> frozenset[str]:
    """The services that declare `key` as an output (every service and the supervisor for the runtime's
    topics; the supervisor for the lockstep clock's)."""
    if _matches(key, SUPERVISOR_OUTPUTS):
        return frozenset({SUPERVISOR})
    if is_runtime_topic(key):
        return frozenset(interfaces()) | {SUPERVISOR}
    return frozenset(d.name for d in interfaces().values()
                     if any(o.topic == key for o in d.outputs))


def subscribers_of(key: str, cfg: Mapping[str, Any] | None = None) -> list[str]:
    """The services that declare `key` as an input (in `cfg`'s configuration, when given)."""
    return [d.name for d in interfaces().values()
            if any(i.topic == key and (cfg is None or applies(i.when, cfg)) for i in d.inputs)]


def replays_anything(name: str) -> bool:
    return any(o.topic == ANY_TOPIC for o in interface(name).outputs)
