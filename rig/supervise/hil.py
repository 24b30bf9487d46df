"""Hardware in the loop: leaving services out of `rig up` for adapters or real hardware to replace.

Lockstep needs every participant to be a rig node that the clock master steps; hardware lives on the
wall clock. So leaving out a lockstep participant (`rig up --without NAME` with run.clock =
lockstep) is refused with the reason and the fix; in real time the supervisor checks instead that
something publishes what the left-out service would have (rig.supervise.topic_watch).
"""

from __future__ import annotations

from typing import Any

from rig.config import ConfigError


def apply_without(cfg: dict[str, Any], names: list[str]) -> None:
    """Disable the named services; refuse to leave out a lockstep participant in lockstep."""
    from rig.services import needed, steps_in_lockstep

    refused = []
    for name in names:
        if name not in cfg["services"]:
            raise ConfigError(f"--without: unknown service {name!r}; known: {', '.join(cfg['services'])}")
        if cfg["run"]["clock"] == "lockstep" and steps_in_lockstep(name) and needed(cfg, name):
            refused.append(name)
        cfg["services"][name]["enabled"] = False
    if refused:
        raise ConfigError(
            f"--without {','.join(refused)}: {', '.join(refused)} "
            f"{'is a lockstep participant' if len(refused) == 1 else 'are lockstep participants'} "
            "(its declared interface), and lockstep needs every participant to be a rig node stepped by the clock "
            "master. Hardware or an adapter in the loop runs on the wall clock: add --clock realtime.")


def standalone_config(path: str) -> dict[str, Any]:
    """The config of a service started without a supervisor (`python -m rig.supervise.runner NAME CONFIG.toml`,
    systemd on a companion computer): real time only, since no clock master steps it."""
    from rig.config import load

    cfg = load(path)
    if cfg["run"]["clock"] != "realtime":
        raise SystemExit(f"rig.supervise.runner: {path}: run.clock = {cfg['run']['clock']!r}; a service started on "
                         "its own has no lockstep clock master: set run.clock = \"realtime\"")
    return cfg
