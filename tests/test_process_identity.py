"""rig.supervise.process_identity: a process named by boot id, pid and start time, not by its pid alone."""

from __future__ import annotations

import os
import subprocess
import sys

from rig.supervise import process_identity


def test_a_process_is_alive_until_it_exits_and_its_identity_then_stays_dead() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import sys; sys.stdin.read()"], stdin=subprocess.PIPE)
    ident = process_identity.identity(child.pid)
    assert ident and process_identity.resolve(ident) == child.pid and process_identity.alive(ident)
    child.communicate(b"")  # it exits
    assert not process_identity.alive(ident)


def test_the_same_pid_with_another_start_time_or_boot_is_another_process() -> None:
    boot, pid, start = process_identity.identity(os.getpid()).rsplit(":", 2)
    assert process_identity.alive(f"{boot}:{pid}:{start}")
    assert not process_identity.alive(f"{boot}:{pid}:{int(start) + 1}")  # pid reused by a later process
    assert process_identity.resolve(f"another-boot:{pid}:{start}") is None  # another host (an ssh prefix)
    assert process_identity.resolve("") is None and process_identity.resolve("not an identity") is None
