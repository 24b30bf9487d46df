"""A service's declared interface: what it reads, what it writes, its timers, its config section, how
the lockstep master steps it, when the supervisor stops and restarts it, and how it is scheduled.

Each service declares one `ServiceInterface` in its folder (`services/NAME/interface.py`, constant
`INTERFACE`), and rig.services lists the folders: that one line registers it. Everything about
the graph is derived from these declarations: the services the config knows, the supervisor's start,
stop and standby orders, the lockstep participants and their causal order, the topic tables of
docs/protocol.md and docs/hardware.md. The node enforces them: publishing or subscribing to a topic
the service did not declare raises `UndeclaredTopic`, and a name without a declaration cannot start.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

Validation = Literal["standard", "standard+own", "none"]


class UndeclaredTopic(RuntimeError):
    """A node used a topic its service's interface does not declare."""


class UndeclaredService(KeyError):
    """A service name that no registered interface declares."""

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True, slots=True)
class Input:
    """A subscription.

    reactive: in lockstep a message wakes the service at its delivery time (it publishes in
    response); otherwise (lazy) deliveries may be batched into the service's next step, still in
    time order. validation: "standard" = the runtime's checks of the topic's type (rig.runtime.validation);
    "standard+own" = those plus the service's own check, passed as `validate=` in setup; "none".
    when: (config key, value): subscribed only in that configuration, e.g. ("flow.mode", "vision").
    raw: the service reads the bus itself (undecoded payloads, the recorder), not through the node.
    """

    topic: str
    reactive: bool = False
    validation: Validation = "standard"
    when: tuple[str, Any] | None = None
    raw: bool = False
    rate: str = ""  # what the service needs of it (docs: a config key, or words)
    stamp: str = ""
    note: str = ""


@dataclass(frozen=True, slots=True)
class Output:
    """A publication. rate: a config key holding its rate, or words ("event", "per frame pair");
    stamp: what its header stamp is and its frame (docs/hardware.md)."""

    topic: str
    when: tuple[str, Any] | None = None
    rate: str = ""
    stamp: str = ""
    note: str = ""


@dataclass(frozen=True, slots=True)
class Timer:
    """A periodic callback; `rate` is a config key holding the rate (Hz) or a fixed rate."""

    name: str
    rate: str | float
    note: str = ""


@dataclass(frozen=True, slots=True)
class Sched:
    """Real-time scheduling defaults (services.NAME.sched / priority / nice / mlockall)."""

    policy: Literal["fifo", "rr", "other"] = "other"
    priority: int = 1
    nice: int = 0
    mlockall: bool = False


ANY_TOPIC = "rig/**"  # outputs of a service that publishes what it is given (replay)


@dataclass(frozen=True, slots=True)
class ServiceInterface:
    """One service's declaration (see the module docstring).

    lockstep: rank in the lockstep master's causal order within one sim instant (producers first,
    lower first); None = not stepped (it runs on the wall clock in both modes: recorder, ground
    station). start_stage: in real time the supervisor starts stage 0 (the recorder: every stream
    from its first message), then 1, then 2 (the controller: the flight begins once the rig is up),
    each once the one before has its tokens. stop_rank: the supervisor stops lower ranks first (the
    controller first, no more commands; the recorder last, it records the rest). standby_rank: real
    time, standbys are started in this order (the control chain's first). needed: whether the
    configuration needs the service at all once it is enabled (e.g. no camera with oracle flow),
    with `needed_doc` saying when.
    """

    name: str
    node: str  # module whose `setup(node)` builds the service
    summary: str
    inputs: tuple[Input, ...] = ()
    outputs: tuple[Output, ...] = ()
    timers: tuple[Timer, ...] = ()
    config: tuple[str, ...] = ()  # config sections the service reads (besides run, links, validation)
    # Config sections the service owns, declared here rather than in rig/config_schema.py: section name
    # -> {key: protocol.config_keys.Key}. They join the schema (docs/config.md, validation at load).
    config_schema: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    lockstep: int | None = None
    start_stage: int = 1  # real time: started in stages, lower first, each once the one before is up
    stop_rank: int = 50
    standby_rank: int = 50
    enabled: bool = True  # default of services.NAME.enabled
    sched: Sched = field(default_factory=Sched)
    needed: Callable[[Mapping[str, Any]], bool] | None = None
    needed_doc: str = ""
    replaceable: bool = True  # `rig replay --replace` / hardware adapters may stand in for it

    def input(self, topic: str) -> Input | None:
        for i in self.inputs:
            if i.topic == topic:
                return i
        return None

    def timer(self, name: str) -> Timer:
        for t in self.timers:
            if t.name == name:
                return t
        raise UndeclaredTopic(f"{self.name}: timer {name!r} is not declared in its interface "
                              f"(declared: {', '.join(t.name for t in self.timers) or 'none'})")

    @property
    def observer(self) -> bool:
        """It only watches: it publishes nothing of the contract, so nothing waits on it."""
        return not self.outputs



def config_value(cfg: Mapping[str, Any], dotted: str) -> Any:
    value: Any = cfg
    for part in dotted.split("."):
        value = value[part]
    return value


def applies(when: tuple[str, Any] | None, cfg: Mapping[str, Any]) -> bool:
    return when is None or config_value(cfg, when[0]) == when[1]


def timer_rate(timer: Timer, cfg: Mapping[str, Any]) -> float:
    return float(config_value(cfg, timer.rate) if isinstance(timer.rate, str) else timer.rate)
