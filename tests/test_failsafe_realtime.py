"""Real time: `rig cmd link rig/flow subscriber=controller drop=1.0` in mid-landing ends in a soft
touchdown on the land failsafe (before it: an open-loop descent that hit the deck at 1.08 m/s)."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from rig.record.analysis import messages, stamp_s
from rig.runtime.ros2_graph import zenoh_key
from tests.conftest import RigProcess
from tests.test_ground_station import rig_command

SAFE = 0.5  # (m/s) relative touchdown speed

pytestmark = pytest.mark.faults  # a real-time link cut, with the fault campaign (`make test-faults`)


def test_flow_cut_by_an_operator_mid_landing_lands_softly(tmp_path: Path) -> None:
    import zenoh

    from protocol import codec
    from protocol import messages as m

    out = tmp_path / "rt"
    # 3 m up: the landing outlasts `rig cmd` starting up on a busy machine (seconds).
    rig = RigProcess(out, "--clock", "realtime", "--set", "flow.mode=oracle", "--set", "scenario.land_at=3.0",
                     "--set", "run.startup_timeout=120", "--set", "vehicle.initial_position=[0.0, 0.0, -3.0]",
                     "--duration", "90")
    landing_steps = 0
    seen = threading.Condition()

    def on_status(sample: zenoh.Sample) -> None:
        nonlocal landing_steps
        st = codec.decode(m.ControllerStatus, bytes(sample.payload))
        with seen:
            if st.phase == "landing":
                landing_steps += 1
                seen.notify_all()

    try:
        rig.wait_ready(timeout=120)
        sub = rig.session().declare_subscriber(zenoh_key("rig/controller/status"), on_status)
        with seen:  # 1.5 s into the landing (15 Hz status)
            assert seen.wait_for(lambda: landing_steps >= 22, timeout=90), "no landing"
        res = rig_command(rig.endpoint, "link", "rig/flow", "subscriber=controller", "drop=1.0")
        assert res.returncode == 0 and "accepted" in res.stdout, res
        sub.undeclare()
        rig.proc.wait(timeout=90)  # ends 1 s after touchdown
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    rec = out / "rig.mcap"
    contact = next(c for c in messages(rec, "rig/vehicle/contact") if c.in_contact)
    assert 0.0 < contact.relative_velocity.z <= SAFE, contact
    cut = next(stamp_s(e) for e in messages(rec, "rig/events") if e.code == "link.changed")
    status = [(stamp_s(s), s.phase) for s in messages(rec, "rig/controller/status")]
    after = [p for t, p in status if cut + 0.6 < t < stamp_s(contact)]
    assert after and set(after) == {"failsafe"}, sorted(set(after))  # no flow: it landed on the failsafe
    assert any(p == "landing" for t, p in status if t < cut)
    entered = [e for e in messages(rec, "rig/events") if e.code == "phase.failsafe"]
    assert entered and entered[0].text.startswith("failsafe: landing -> failsafe (flow stale")
