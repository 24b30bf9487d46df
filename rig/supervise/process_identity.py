"""Which process is the supervisor: boot id, pid and start time, so that a service can tell when it
is gone even when it is not the service's parent (a command prefix such as sudo or a wrapper
script stays in between and outlives it).

A pid alone is reused; with the kernel's boot id and the process's start time (clock ticks since
boot, /proc/PID/stat field 22) it names one process of one boot. On another host (an ssh prefix)
or in another pid namespace the identity does not resolve, and the service falls back to
watching its parent.
"""

from __future__ import annotations

from pathlib import Path

from rig.runtime.clock import boot_id


def _boot_id() -> str | None:
    return boot_id() or None


def _start_time(pid: int) -> str | None:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    # The command name (field 2) is in parentheses and may hold spaces: split after its last ')'.
    fields = stat.rsplit(")", 1)[-1].split()
    return fields[19] if len(fields) > 19 else None


def identity(pid: int) -> str:
    """"BOOT_ID:PID:START" of a running process on this host, "" where /proc cannot tell."""
    boot, start = _boot_id(), _start_time(pid)
    return f"{boot}:{pid}:{start}" if boot and start else ""


def resolve(ident: str) -> int | None:
    """The pid of the process `ident` names if it runs on this host and in this pid namespace now."""
    try:
        boot, pid_s, start = ident.rsplit(":", 2)
        pid = int(pid_s)
    except ValueError:
        return None
    if boot != _boot_id() or _start_time(pid) != start:
        return None
    return pid


def alive(ident: str) -> bool:
    """Whether the process `ident` names still runs (False once it has exited, even if its pid is reused)."""
    return resolve(ident) is not None
