"""Entry point of one service process: `python -m rig.supervise.runner SERVICE CONFIG.json`."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path

from protocol.topics import STANDBY
from rig.config import loads_resolved
from rig.runtime import realtime as rt_settings
from rig.runtime.gc_batch import batched_collection, run_threshold
from rig.runtime.logs import setup_logging
from rig.supervise import process_identity

PARENT_POLL_S = 0.5


def _end_with_supervisor(stop: threading.Event, supervisor: str) -> None:
    """Started by a supervisor: stop, as on SIGTERM, when it is gone (killed, crashed), rather than
    run on as an orphan with a liveliness token and a recording of its own. Two signs: the parent
    changes (a dead parent's children are handed to another process), or the supervisor named by
    run.supervisor (rig.supervise.process_identity) has exited, which also holds behind a command prefix that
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
            else:
                continue
            # Nobody is left to SIGKILL a shutdown that hangs (a Zenoh session close waiting on a
            # callback was seen to keep an orphaned controller alive for 40 min): end it ourselves.
            time.sleep(ORPHAN_EXIT_S)
            log.error("still running %.0f s after the supervisor was gone: exiting", ORPHAN_EXIT_S)
            logging.shutdown()
            os._exit(1)

    threading.Thread(target=watch, daemon=True, name="supervisor-watch").start()


STANDBY_KEY = STANDBY
ORPHAN_EXIT_S = 10.0  # (s) an orphan whose shutdown has not ended by then exits at once


def _wait_for_go(stop: threading.Event) -> bool:
    """A standby: until the supervisor writes "go" on stdin (True), or a stop or end of file (False)."""
    import select

    fd = sys.stdin.fileno()
    while not stop.is_set():
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            return os.read(fd, 64).startswith(b"go")
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rig-service", description=__doc__)
    ap.add_argument("service")
    ap.add_argument("config", help="resolved config (JSON) written by the supervisor, or a TOML config "
                    "for a service started on its own (real time only)")
    ap.add_argument("--standby", action="store_true", help="real time: import everything and open the Zenoh "
                    "session, then wait for \"go\" on stdin (the supervisor's fast restart) before the setup")
    args = ap.parse_args(argv)
    from protocol.interface import UndeclaredService
    from rig.services import interface

    try:
        decl = interface(args.service)  # an undeclared service cannot start
    except UndeclaredService as exc:
        print(f"rig.supervise.runner: {exc}", file=sys.stderr)
        return 2
    t_start = time.monotonic()
    if args.config.endswith(".toml"):  # started on its own (systemd on a companion computer)
        from rig.supervise.hil import standalone_config

        cfg = standalone_config(args.config)
    else:
        cfg = loads_resolved(Path(args.config).read_text())
    setup_logging(args.service)
    log = logging.getLogger("rig")
    realtime = cfg["run"]["clock"] == "realtime"
    if realtime:  # lockstep runs faster with Python's default (fewer switches)
        sys.setswitchinterval(float(cfg["run"]["switch_interval_ms"]) / 1e3)
    # (before any thread starts: threads inherit it)
    standby_note = rt_settings.standby_start(cfg) if realtime and args.standby else ""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    if not args.config.endswith(".toml"):
        _end_with_supervisor(stop, str(cfg["run"].get("supervisor") or ""))
    lockstep = cfg["run"]["clock"] == "lockstep" and decl.lockstep is not None
    applied = None
    # Real time: the scheduling settings (rig.runtime.realtime) of a service raised above the normal policy
    # before the imports and the Zenoh session, whose threads inherit them: its start-up runs at its
    # priority too. A service lowered (nice > 0) takes them once set up, so that its start does not hold
    # back the rig's (the supervisor starts the controller once the others are up). A standby starts at
    # nice 5 or the normal policy (it must not compete with the rig it waits beside: standby_start) and
    # takes them at the go.
    sc = cfg["services"].get(args.service, {})
    early = sc.get("sched") in ("fifo", "rr") or int(sc.get("nice", 0)) < 0
    if realtime and not args.standby:
        applied = rt_settings.prepare(args.service, cfg)
        if early:
            applied.schedule()
    from rig.runtime.node import Node
    from rig.runtime.transport import open_bus
    from rig.services import setup_function

    setup = setup_function(args.service)
    bus = open_bus(cfg, service=args.service)
    try:
        if args.standby:
            if realtime:  # affinity, memory lock and the frozen imports now; the policy at the go
                applied = rt_settings.prepare(args.service, cfg)
                applied.pre_freeze()
            token = bus.session.liveliness().declare_token(STANDBY_KEY + args.service)
            log.info("%s standby ready after %.3f s (imported, Zenoh session open, %s): waiting for the go",
                     args.service, time.monotonic() - t_start, standby_note)
            go = _wait_for_go(stop)
            token.undeclare()
            if not go:
                return 0
            t_start = time.monotonic()
            log.info("%s standby: go", args.service)
            if applied is not None:
                applied.schedule()
        node = Node(args.service, cfg, bus, lockstep=lockstep)
        setup(node)
        if applied is not None:
            if not early and not args.standby:
                applied.schedule()
            node.idle_hook = applied.keep_gc_off_the_hot_path()
            applied.guard_runaway()
            guard = applied.static.get("runaway") or {}
            if guard.get("applied") and not lockstep:
                rt_settings.RunawayWatch(node.callback_busy, float(guard["seconds"])).start(stop)
            node.process_info = applied.report
        node.start()  # the liveliness token last: "up" is up as configured
        log.info("%s set up in %.3f s%s", args.service, time.monotonic() - t_start,
                 " since the go" if args.standby else "")
        log.info("%s up (%s)", args.service, "lockstep" if lockstep else "realtime")

        # In lockstep the observers too (rig.runtime.gc_batch): they take every message of the run.
        gc_threshold = run_threshold(cfg)

        def run() -> None:
            with batched_collection(gc_threshold):
                if lockstep:
                    node.run_lockstep(stop)
                else:
                    node.run_realtime(stop)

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
