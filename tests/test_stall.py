"""A real-time service that stalls for less than its Zenoh lease (a busy machine, a paused VM, a long
swap-in: here SIGSTOP for 1 s) is not restarted: it goes on. It must go on from what came meanwhile,
not from what it knew when it stopped: its timers rejoin their grid instead of firing every missed
tick at once (rig.runtime.exec_realtime)."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

from protocol.stamps import to_ns
from protocol.topics import CONTROLLER_STATUS
from rig.record.analysis import messages
from rig.runtime import clock
from rig.tools.faults import PhaseWatch, recorded_events
from tests.conftest import RigProcess

HOVER = ["--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "60", "--set", "flow.mode=oracle"]
STALL_S = 1.0


def test_a_controller_stalled_for_a_second_hovers_on(tmp_path: Path) -> None:
    """Before: the catch-up ticks ran before the flow that had come during the stall was delivered, saw
    it 0.4 s old (stale), and sent the vehicle into the failsafe descent, down to the deck (auto_resume
    is off by default)."""
    out = tmp_path / "run"
    rig = RigProcess(out, *HOVER)
    try:
        rig.wait_ready()
        phases = PhaseWatch(rig.session())
        assert phases.wait({"hover"}, 0.0, 30.0) is not None
        pid = rig.pids()["controller"]
        t_stop = clock.now_ns()
        os.kill(pid, signal.SIGSTOP)
        time.sleep(STALL_S)  # the fault: a stall of this length
        os.kill(pid, signal.SIGCONT)
        t_cont = clock.now_ns()
        n0 = len(phases.since(0.0))
        deadline = time.monotonic() + 30.0
        while len(phases.since(0.0)) < n0 + 45 and time.monotonic() < deadline:
            time.sleep(0.1)  # 3 s of statuses after the stall (polling what a callback appends)
        after = phases.since(0.0)[n0:]
        phases.close()
        assert rig.pids()["controller"] == pid, "the stalled controller was restarted"
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    assert len(after) >= 45 and set(after) == {"hover"}, sorted(set(after))
    events = recorded_events(out / "rig.mcap")
    codes = [e.code for e in events]
    assert "phase.failsafe" not in codes, [(e.code, e.text) for e in events if e.code.startswith("phase.")]
    assert "service.unresponsive" not in codes and "service.died" not in codes
    # The plant held the last command for vehicle.command_timeout (0.5 s), then levelled: the stall was real.
    assert "plant.command_timeout" in codes
    # No status stamped inside the stall: the missed ticks were not run afterwards with their old times.
    inside = [s for s in messages(out / "rig.mcap", CONTROLLER_STATUS)
              if t_stop + 0.2e9 < to_ns(s.header.stamp) < t_cont - 0.2e9]
    assert not inside, f"{len(inside)} statuses stamped during the stall"
