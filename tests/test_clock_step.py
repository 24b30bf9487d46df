"""A step of the host's wall clock under a real-time rig (rig.runtime.clock): the timers, the stamps
and the estimates go on as if nothing happened, and the supervisor reports the step.

The test steps this machine's real clock (CLOCK_REALTIME) back by 3 s and forward again, so it needs
CAP_SYS_TIME and belongs to the fault campaign (`make test-faults`). Before the rig clock, the step
back stalled every timer for 3.07 s and left the eq 34 height estimate 0.4 m below the deck."""

from __future__ import annotations

import itertools
import os
import threading
import time
from pathlib import Path

import pytest

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_ns
from rig.record.analysis import messages
from rig.runtime.ros2_graph import zenoh_key
from rig.tools.faults import event_data
from tests.conftest import RigProcess

pytestmark = pytest.mark.faults

STEP_S = 3.0


def _step_wall_clock(delta_s: float) -> None:
    time.clock_settime_ns(time.CLOCK_REALTIME, time.time_ns() + round(delta_s * 1e9))


def test_a_step_of_the_wall_clock_changes_nothing_the_rig_computes(tmp_path: Path) -> None:
    if os.geteuid() != 0:
        pytest.fail("stepping the wall clock needs root (CAP_SYS_TIME): run `make test-faults` as root")
    out = tmp_path / "rt"
    rig = RigProcess(out, "--clock", "realtime", "--set", "scenario.land_at=-1", "--set", "flow.mode=oracle",
                     "--duration", "60")
    arrivals: list[tuple[float, str, int]] = []  # (monotonic arrival, phase, header stamp)
    lock = threading.Lock()

    def on_status(sample: object) -> None:
        st = codec.decode(m.ControllerStatus, sample.payload.to_bytes())  # type: ignore[attr-defined]
        with lock:
            arrivals.append((time.monotonic(), st.phase, to_ns(st.header.stamp)))

    stepped = 0.0
    try:
        rig.wait_alive(["controller", "vehicle-plant", "flow-estimator", "recorder"])
        rig.session().declare_subscriber(zenoh_key("rig/controller/status"), on_status)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and sum(p == "hover" for _, p, _ in arrivals) < 30:
            time.sleep(0.05)  # polling the list the callback fills: nothing to wait on but it
        t_back = time.monotonic()
        _step_wall_clock(-STEP_S)
        stepped = -STEP_S
        time.sleep(3 * STEP_S)  # the 3 s the timers used to stall, and as long again
        _step_wall_clock(STEP_S)
        stepped = 0.0
        t_fwd = time.monotonic()
        time.sleep(STEP_S)
    finally:
        if stepped:
            _step_wall_clock(-stepped)
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    with lock:
        seen = [a for a in arrivals if a[0] > t_back - 1.0]
    assert seen and seen[-1][0] > t_fwd + 0.5 * STEP_S, "statuses stopped"
    # At 15 Hz a status every 67 ms: no stall (it was 3.07 s), no failsafe, stamps that neither stop nor jump.
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(seen)]
    assert max(gaps) < 1.0, max(gaps)
    assert {p for _, p, _ in seen} == {"hover"}
    stamp_steps = [(b[2] - a[2]) / 1e9 for a, b in itertools.pairwise(seen)]
    assert min(stamp_steps) > 0 and max(stamp_steps) < 1.0, (min(stamp_steps), max(stamp_steps))
    # The supervisor reported both steps, with their sizes.
    events = messages(out / "rig.mcap", "rig/events")
    steps = [float(event_data(e)["step_s"]) for e in events if e.code == "clock.wall_step"]
    assert len(steps) == 2 and abs(steps[0] + STEP_S) < 0.2 and abs(steps[1] - STEP_S) < 0.2, steps
    assert not [e for e in events if e.code.startswith("phase.failsafe")]
