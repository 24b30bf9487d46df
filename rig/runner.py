"""Entry point of one service process: `python -m rig.runner SERVICE CONFIG.json`."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from rig import process_identity
from rig.config import loads_resolved
from rig.logs import setup_logging
from rig.node import Node
from rig.services import setup_function
from rig.transport import ZenohBus, zenoh_config

PARENT_POLL_S = 0.5


def _end_with_supervisor(stop: threading.Event, supervisor: str) -> None:
    """Started by a supervisor: stop, as on SIGTERM, when it is gone (killed, crashed), rather than
    run on as an orphan with a liveliness token and a recording of its own. Two signs: the parent
    changes (a dead parent's children are handed to another process), or the supervisor named by
    run.supervisor (rig.process_identity) has exited, which also holds behind a command prefix that
    stays in between, such as sudo or a wrapper script."""
    parent = os.getppid()
    watched = supervisor if process_identity.resolve(supervisor) is not None else ""
    log = logging.getLogger("rig")

    def watch() -> None:
        while not stop.wait(PARENT_POLL_S):
            if os.getppid() != parent:
                log.warning("the supervisor (parent pid %d) is gone: stopping", parent)
                stop.set()
            elif watched and not process_identity.alive(watched):
                log.warning("the supervisor (%s) is gone: stopping", watched.rsplit(":", 2)[1])
                stop.set()

    threading.Thread(target=watch, daemon=True, name="supervisor-watch").start()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rig-service", description=__doc__)
    ap.add_argument("service")
    ap.add_argument("config", help="resolved config (JSON) written by the supervisor, or a TOML config "
                    "for a service started on its own (real time only)")
    args = ap.parse_args(argv)
    if args.config.endswith(".toml"):  # started on its own (systemd on a companion computer)
        from rig.hil import standalone_config

        cfg = standalone_config(args.config)
    else:
        cfg = loads_resolved(Path(args.config).read_text())
    setup_logging(args.service)
    if cfg["run"]["clock"] == "realtime":  # lockstep runs faster with Python's default (fewer switches)
        sys.setswitchinterval(float(cfg["run"]["switch_interval_ms"]) / 1e3)
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if not args.config.endswith(".toml"):
        _end_with_supervisor(stop, str(cfg["run"].get("supervisor") or ""))
    lockstep = cfg["run"]["clock"] == "lockstep" and args.service in cfg["lockstep"]["order"]
    setup = setup_function(args.service)
    bus = ZenohBus(zenoh_config(cfg, service=args.service))
    try:
        node = Node(args.service, cfg, bus, lockstep=lockstep)
        setup(node)
        node.start()
        logging.getLogger("rig").info("%s up (%s)", args.service, "lockstep" if lockstep else "realtime")
        run = (lambda: node.run_lockstep(stop)) if lockstep else (lambda: node.run_realtime(stop))
        try:
            profile_dir = os.environ.get("RIG_PROFILE")  # a folder: write SERVICE.prof (cProfile)
            if profile_dir:
                import cProfile

                cProfile.runctx("run()", globals(), {"run": run}, str(Path(profile_dir) / f"{args.service}.prof"))
            else:
                run()
        finally:
            node.close()
    finally:
        # Closing the session before the interpreter exits: a callback subscriber otherwise
        # keeps the process alive.
        bus.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
