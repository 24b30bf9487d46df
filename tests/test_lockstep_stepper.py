"""The distributed master's stepper (ZenohStepper) over a real Zenoh session."""

from __future__ import annotations

import time

import pytest

from protocol import codec
from protocol import messages as m
from rig.config import defaults
from rig.runtime.lockstep import LockstepError, ZenohStepper
from rig.runtime.node import ACK_KEY, STEP_KEY
from rig.runtime.transport import ZenohBus, zenoh_config
from tests.conftest import endpoint, zenoh_router


def test_a_death_elsewhere_ends_the_wait_for_an_ack_and_names_the_dead_service() -> None:
    # The oracle estimator, stepped, waits for the plant's odometry: a killed plant means it never
    # acknowledges. The wait must end on the plant's death, not at the ack timeout (30 s).
    cfg = defaults()
    cfg["zenoh"]["endpoint"] = ep = endpoint()
    deaths: list[str | None] = [None, None, "vehicle-plant"]

    def dead(released: frozenset[str]) -> str | None:
        return deaths.pop(0) if len(deaths) > 1 else deaths[0]

    with zenoh_router(ep):
        bus = ZenohBus(zenoh_config(cfg), domain=0)
        try:
            stepper = ZenohStepper(bus, timeout=30.0, dead=dead)
            t0 = time.monotonic()
            with pytest.raises(LockstepError) as err:
                stepper.step("flow-estimator", m.LockstepStep(step=7, time_ns=10**8, services=["flow-estimator"]))
            waited = time.monotonic() - t0
        finally:
            bus.close()
    assert "vehicle-plant died during step 7" in str(err.value)
    assert "while flow-estimator was stepped" in str(err.value)
    assert waited < 10.0, waited  # polled every 50 ms; 30 s would be the timeout


def test_an_ack_ends_the_wait() -> None:
    cfg = defaults()
    cfg["zenoh"]["endpoint"] = ep = endpoint()
    with zenoh_router(ep):
        bus = ZenohBus(zenoh_config(cfg), domain=0)
        try:
            stepper = ZenohStepper(bus, timeout=30.0, dead=lambda _released: None)

            def on_step(key: str, payload: bytes, att: bytes | None) -> None:
                step = codec.decode(m.LockstepStep, payload)
                bus.put(ACK_KEY + "controller", codec.encode(m.LockstepAck(service="controller", step=step.step)))

            bus.subscribe(STEP_KEY + "controller", on_step)
            ack = stepper.step("controller", m.LockstepStep(step=3, time_ns=0, services=["controller"]),
                               retry_s=0.2)
        finally:
            bus.close()
    assert ack.service == "controller" and ack.step == 3


def test_a_participant_that_acknowledged_its_stop_may_exit_while_the_next_gets_its_own() -> None:
    """The end of a run: each participant gets a stop step in turn. The plant acknowledges its own and
    exits; the flow estimator's stop must not be taken for a step during which the plant died."""
    cfg = defaults()
    cfg["zenoh"]["endpoint"] = ep = endpoint()
    exited: set[str] = set()

    def dead(released: frozenset[str]) -> str | None:
        return next((n for n in sorted(exited) if n not in released), None)

    with zenoh_router(ep):
        bus = ZenohBus(zenoh_config(cfg), domain=0)
        try:
            stepper = ZenohStepper(bus, timeout=30.0, dead=dead)

            def answer(name: str, exits: bool) -> None:
                def on_step(key: str, payload: bytes, att: bytes | None) -> None:
                    step = codec.decode(m.LockstepStep, payload)
                    bus.put(ACK_KEY + name, codec.encode(m.LockstepAck(service=name, step=step.step)))
                    if exits and step.stop:
                        exited.add(name)  # its process ends at once
                bus.subscribe(STEP_KEY + name, on_step)

            answer("vehicle-plant", exits=True)
            stepper.step("vehicle-plant", m.LockstepStep(step=9, time_ns=10**9, services=["vehicle-plant"], stop=True))
            assert exited == {"vehicle-plant"}

            def late_ack(key: str, payload: bytes, att: bytes | None) -> None:
                step = codec.decode(m.LockstepStep, payload)
                time.sleep(0.2)  # (it acknowledges after a few of the stepper's 50 ms looks at the deaths)
                bus.put(ACK_KEY + "flow-estimator", codec.encode(m.LockstepAck(service="flow-estimator",
                                                                               step=step.step)))

            bus.subscribe(STEP_KEY + "flow-estimator", late_ack)
            ack = stepper.step("flow-estimator", m.LockstepStep(step=10, time_ns=10**9,
                                                               services=["flow-estimator"], stop=True))
            # A death before the stop still ends a wait.
            exited.add("controller")
            with pytest.raises(LockstepError, match="controller died during step 11"):
                stepper.step("moving-deck", m.LockstepStep(step=11, time_ns=10**9, services=["moving-deck"]))
        finally:
            bus.close()
    assert ack.service == "flow-estimator" and ack.step == 10
