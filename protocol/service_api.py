"""What a service may use of the node it is given in `setup(node)`: the runtime's side of the contract.

Services import nothing from rig/; they type their setup with `ServiceNode`, and mypy checks that the
runtime's node (rig.runtime.node.Node) provides all of it where the runner hands one to a setup function."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Protocol

from protocol.message_classes import Time

CommandHandler = Callable[[str, dict[str, str]], "tuple[bool, str] | None"]


class Publication(Protocol):
    key: str

    def publish(self, msg: Any) -> None: ...

    def publish_raw(self, payload: bytes) -> None: ...


class ServiceNode(Protocol):
    name: str
    cfg: dict[str, Any]
    log: logging.Logger
    seed: int
    epoch_ns: int  # scenario time 0: sim time 0 in lockstep, the supervisor's start in real time

    def now_ns(self) -> int: ...

    def now(self) -> float: ...

    def elapsed(self) -> float: ...

    def model_time(self, stamp: Time) -> float: ...

    def stamp_at(self, model_time: float) -> Time: ...

    def stamp(self) -> Time: ...

    def publisher(self, key: str) -> Publication: ...

    # Topics and timers are the ones the service declares (protocol.interface): anything else raises
    # UndeclaredTopic. Whether an input is reactive and how it is checked is in its declaration.
    def subscribe(self, key: str, callback: Callable[[Any], None], *,
                  validate: Callable[[Any], str | None] | None = None) -> None: ...

    def timer(self, name: str, callback: Callable[[], None], *, phase_s: float = 0.0) -> object: ...

    def schedule(self, name: str, times_ns: list[int], callback: Callable[[], None]) -> object: ...

    def event(self, code: str, text: str = "", level: int = 20, **data: Any) -> None: ...

    def on_command(self, handler: CommandHandler) -> None: ...

    def on_params(self, getter: Callable[[], dict[str, Any]]) -> None: ...

    def on_shutdown(self, hook: Callable[[], None]) -> None: ...

    def request_stop(self, reason: str) -> None: ...

    def reject(self, key: str, reason: str, detail: str = "", src: str | None = None, n: int = 1) -> None: ...

    def call_soon(self, fn: Callable[[], None]) -> None: ...
