"""What the controller produces: the status of each step (rig_msgs/ControllerStatus), its events
(rig_msgs/Event) and the step's whole output."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.controller.hover import Vec3
from services.controller.phases import Phase

# Event levels of rig_msgs/Event.
DEBUG, INFO, WARN, ERROR = 10, 20, 30, 40


@dataclass(frozen=True)
class ControllerStatus:
    """Mirror of rig_msgs/ControllerStatus (one per step)."""

    stamp: float  # (s) step time
    input_stamp: float | None  # (s) stamp of the flow sample used; None before any sample
    phase: str
    alarm: str  # "" or "; "-joined: failsafe reason, eq 26 warning, oscillation
    w_setpoint: Vec3  # (1/s)
    w_measured: Vec3  # (1/s) flow of the sample used (0 before any sample)
    integral: Vec3  # (1) ∫ w dτ of eq 8
    u: Vec3  # (N)
    position_estimate: Vec3  # (m) ξ~ of eq 34 (z = -γ h0)
    gamma: float  # (1) h / h0, eq 35
    kp: float
    ki: float
    k: float
    omega_star: float
    k_min: float
    gain_margin: float  # k / k_min, inf when k_min = 0
    flow_age: float  # (s) stamp - input_stamp; nan before any sample
    oscillation_metric: float
    oscillation_detected: bool


@dataclass(frozen=True)
class ControllerEvent:
    """An event for rig_msgs/Event: phase changes (code "phase.<to>"), parameter changes, warnings."""

    time: float  # (s)
    level: int  # DEBUG, INFO, WARN, ERROR
    code: str
    text: str
    data: dict[str, str] = field(default_factory=dict)


@dataclass(frozen=True)
class StepOutput:
    """Everything one step produces."""

    t: float  # (s) step time
    u: Vec3  # (N) thrust vector, world NED, after limits
    thrust: float  # (N) |u|
    attitude: tuple[float, float, float, float]  # desired R_d as (x, y, z, w), body FRD -> world NED
    yaw: float  # (radians)
    input_stamp: float | None  # (s) stamp of the flow sample used
    phase: Phase
    status: ControllerStatus
    events: tuple[ControllerEvent, ...]  # events since the previous step or pop_events()

