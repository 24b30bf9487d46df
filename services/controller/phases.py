"""Phase machine of the controller: idle -> hover -> landing -> touchdown, plus failsafe and abort.

The experiment of Section VI runs two sequential phases, hover (eq 8) then landing (eq 25); this
module adds the operational phases around them. Events and the transitions they cause:

    start      idle -> hover                    operator, or scenario autostart   (needs healthy flow)
    land       hover -> landing                 operator, or scenario land_at      (needs healthy flow)
    hover      landing -> hover                 operator
    abort      hover | landing | failsafe -> abort   operator: climb away          (needs healthy flow)
    abort_done abort -> hover                   the climb lasted abort_duration
    resume     failsafe | abort -> hover        operator, or auto-resume of a hover (needs healthy flow)
    resume_landing  failsafe -> landing         auto-resume of a landing           (needs healthy flow)
    contact    hover | landing | failsafe | abort -> touchdown   contact reported
    failsafe   hover | landing | abort -> failsafe   flow stale / low quality / failed

Abort uses the landing law with the negative set-point -ω_abort (h grows exponentially) for
abort_duration seconds, then hovers. Any other (event, phase) pair is refused with a reason string,
e.g. "land refused: phase is idle". Every accepted transition is logged as a Transition record.

Failsafe thrust: "land" (the default) is the closed-loop descent of land_failsafe.py on the IMU
velocity estimate. The others are open loop (failsafe_command): "descend" holds the last lateral
command (integral frozen) and sets u_z = m g (1 - descent_fraction): a constant downward
acceleration of about g descent_fraction + Δz/m, not a constant rate (it hits the deck at 1-1.6
m/s); "hold" holds the last command; "climb" holds the last lateral command with
u_z = m g (1 + climb_fraction). All are passed through the thrust limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

from services.controller.hover import ThrustLimits, Vec3, vec3


class Phase(StrEnum):
    IDLE = "idle"
    HOVER = "hover"
    LANDING = "landing"
    TOUCHDOWN = "touchdown"
    FAILSAFE = "failsafe"
    ABORT = "abort"


FLOW_PHASES = frozenset({Phase.HOVER, Phase.LANDING, Phase.ABORT})  # phases whose law uses the flow


class FailsafeBehaviour(StrEnum):
    LAND = "land"
    DESCEND = "descend"
    HOLD = "hold"
    CLIMB = "climb"


# Flow status codes of rig_msgs/OpticalFlow.
STATUS_OK = 0
STATUS_DEGRADED = 1
STATUS_FAILED = 2

TABLE: dict[str, dict[Phase, Phase]] = {
    "start": {Phase.IDLE: Phase.HOVER},
    "land": {Phase.HOVER: Phase.LANDING},
    "hover": {Phase.LANDING: Phase.HOVER},
    "abort": {Phase.HOVER: Phase.ABORT, Phase.LANDING: Phase.ABORT, Phase.FAILSAFE: Phase.ABORT},
    "abort_done": {Phase.ABORT: Phase.HOVER},
    "resume": {Phase.FAILSAFE: Phase.HOVER, Phase.ABORT: Phase.HOVER},
    "resume_landing": {Phase.FAILSAFE: Phase.LANDING},
    "contact": {p: Phase.TOUCHDOWN for p in (Phase.HOVER, Phase.LANDING, Phase.FAILSAFE, Phase.ABORT)},
    "failsafe": {p: Phase.FAILSAFE for p in (Phase.HOVER, Phase.LANDING, Phase.ABORT)},
}
NEEDS_FLOW = frozenset({"start", "land", "abort", "resume", "resume_landing"})


@dataclass(frozen=True)
class Transition:
    """One phase change, as the node publishes it (rig_msgs/Event, code "phase.<to>")."""

    time: float  # (s)
    from_phase: Phase
    to_phase: Phase
    reason: str

    @property
    def code(self) -> str:
        return f"phase.{self.to_phase}"


class PhaseMachine:
    """Holds the phase and applies TABLE; logs accepted transitions."""

    def __init__(self, phase: Phase = Phase.IDLE) -> None:
        self._phase = phase
        self._entered = 0.0
        self._log: list[Transition] = []

    @property
    def phase(self) -> Phase:
        return self._phase

    @property
    def entered_at(self) -> float:
        """Time (s) the current phase was entered."""
        return self._entered

    @property
    def transitions(self) -> tuple[Transition, ...]:
        return tuple(self._log)

    def allowed(self, event: str) -> bool:
        return self._phase in TABLE.get(event, {})

    def fire(self, event: str, t: float, reason: str = "", flow_problem: str = "") -> tuple[bool, str]:
        """Apply `event` at time t. flow_problem: "" when the flow is healthy, else why not.

        Returns (accepted, message); on acceptance the Transition is appended to the log.
        """
        if event not in TABLE:
            return False, f"unknown event {event!r}"
        target = TABLE[event].get(self._phase)
        if target is None:
            return False, f"{event} refused: phase is {self._phase}"
        if event in NEEDS_FLOW and flow_problem:
            return False, f"{event} refused: flow unhealthy ({flow_problem})"
        rec = Transition(time=t, from_phase=self._phase, to_phase=target, reason=reason or event)
        self._log.append(rec)
        self._phase = target
        self._entered = t
        return True, f"{event}: {rec.from_phase} -> {rec.to_phase}" + (f" ({reason})" if reason else "")


@dataclass(frozen=True)
class FlowSample:
    """The latest flow sample as given to Controller.on_flow."""

    t_received: float  # (s) time the controller received it
    stamp: float  # (s) exposure time of the newer frame
    w: Vec3  # (1/s) flow, world NED
    quality: float  # (0..1)
    status: int  # STATUS_*


def flow_problem(sample: FlowSample | None, t: float, stale_after: float, min_quality: float,
                 max_age: float = math.inf) -> str:
    """Why the flow cannot be used at time t ("" when healthy).

    Stale: no sample received for more than stale_after seconds (N controller periods).
    Also: status failed, quality below min_quality, or sample older than max_age (t - stamp).
    """
    if sample is None:
        return "no flow received"
    silent = t - sample.t_received
    if silent > stale_after + 1e-9:
        return f"flow stale: no sample for {silent:.3f} s (> {stale_after:.3f} s)"
    if sample.status == STATUS_FAILED:
        return "flow status failed"
    if not sample.quality >= min_quality:
        return f"flow quality {sample.quality:.2f} below {min_quality:.2f}"
    age = t - sample.stamp
    if age > max_age:
        return f"flow too old: age {age:.3f} s (> {max_age:.3f} s)"
    return ""


def failsafe_command(behaviour: FailsafeBehaviour | str, last_u: Sequence[float] | None, mass: float,
                     gravity: float, limits: ThrustLimits, descent_fraction: float = 0.05,
                     climb_fraction: float = 0.05) -> Vec3:
    """Thrust vector (N, world NED) of the open-loop failsafe behaviours (see module doc)."""
    behaviour = FailsafeBehaviour(behaviour)
    if behaviour is FailsafeBehaviour.LAND:
        raise ValueError("the land failsafe is closed loop (land_failsafe.LandFailsafe)")
    ux, uy, uz = vec3(last_u) if last_u is not None else (0.0, 0.0, mass * gravity)
    if behaviour is FailsafeBehaviour.DESCEND:
        uz = mass * gravity * (1.0 - descent_fraction)
    elif behaviour is FailsafeBehaviour.CLIMB:
        uz = mass * gravity * (1.0 + climb_fraction)
    return limits.apply((ux, uy, uz))
