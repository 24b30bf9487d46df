"""Real time: the supervisor's standby processes (services.NAME.standby), kept one per service and
promoted at a restart (a go on the standby's stdin: back in tens of ms instead of a new interpreter)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from rig.services import standby_order

if TYPE_CHECKING:
    from rig.supervise.supervisor import Proc, Supervisor


def keep_standbys(sup: Supervisor) -> None:
    """Real time: one standby per service with services.NAME.standby, started one at a time (each once
    the one before is ready, and only beside a service that is up), at the normal policy."""
    for name, sb in list(sup.standbys.items()):
        if sb.popen.poll() is not None:  # a standby that died: replaced, up to 3 times per service
            del sup.standbys[name]
            sup._standby_ready.discard(name)
            sup._write_pids()
            n = sup._standby_failures[name] = sup._standby_failures.get(name, 0) + 1
            sup.event("standby.died", f"{name}'s standby exited with code {sb.popen.returncode}"
                       + ("" if n < 3 else ": no more standbys for it"), level=30, service=name)
    if any(n not in sup._standby_ready for n in sup.standbys):
        return  # one is still starting
    for name in standby_order(sup.services):
        if (name in sup.procs and name not in sup.standbys and name in sup._alive
                and sup.cfg["services"][name].get("standby", False)
                and sup.cfg["services"][name]["restart"] != "never"
                and sup._standby_failures.get(name, 0) < 3):
            sup._spawn(name, standby=True)
            return

def promote(sup: Supervisor, name: str) -> Proc | None:
    """The ready standby of `name` as the service: its go on stdin. None when there is none."""
    sb = sup.standbys.pop(name, None)
    if sb is None:
        return None
    ready = name in sup._standby_ready
    sup._standby_ready.discard(name)
    if ready and sb.popen.poll() is None and sb.popen.stdin is not None:
        sc = sup.cfg["services"][name]
        if sup._rt_priority:  # permitted: the standby reads its go at its service's priority
            from rig.runtime import realtime

            realtime.raise_process(sb.popen.pid, sc["sched"], int(sc["priority"]), int(sc["nice"]))
        try:
            sb.popen.stdin.write(b"go\n")
            sb.popen.stdin.flush()
            sb.standby = False
            sb.started = time.monotonic()
            sup.procs[name] = sb
            sup._write_pids()
            return sb
        except OSError:  # it died meanwhile
            pass
    sb.popen.kill()
    sup._write_pids()
    return None
