"""The controller service's logic: hover (eq 8), landing (eq 25), gain check (eq 26), position estimate
(eqs 34-35) and the phase machine, behind one class with no messaging.

The node wrapper maps topics to calls:

    rig/.../flow (OpticalFlow)        -> Controller.on_flow(t_now, w, quality, status, stamp)
    rig/vehicle/imu (Imu)             -> Controller.on_imu(t_now, stamp, linear_acceleration, orientation)
    timer at config.rate_hz           -> Controller.step(t_now) -> StepOutput
                                         publish ThrustCommand (u, thrust, attitude, yaw, input_stamp),
                                         ControllerStatus (StepOutput.status), Event per StepOutput.events
    Contact (in_contact = true)       -> Controller.on_contact(t_now)
    DeckInfo                          -> Controller.set_deck_bound(max_vertical_acceleration, t_now)
    GroundCommand                     -> Controller.command(name, parse_key_values(args), t_now)
                                         -> CommandResult(accepted, message); then publish pop_events()

All times are float seconds on one clock (sim time in lockstep). Vectors are world NED tuples.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from protocol.frames import thrust_to_attitude
from protocol.schema_fields import NESTED, schema_field
from services.controller.delay_margin import DelayMargin
from services.controller.flow_gate import FlowGate, FlowGateConfig
from services.controller.gain_condition import GainCondition, check_gain, gain_warning, sine_deck_accel_bound
from services.controller.hover import ZERO3, HoverPI, ThrustLimits, Vec3, vec3
from services.controller.land_failsafe import REENTRY, LandFailsafe, LandFailsafeConfig
from services.controller.landing import LandingLaw
from services.controller.oscillation import OscillationDetector
from services.controller.phases import (
    FLOW_PHASES,
    NEEDS_FLOW,
    STATUS_FAILED,
    STATUS_OK,
    FailsafeBehaviour,
    FlowSample,
    Phase,
    PhaseMachine,
    Transition,
    failsafe_command,
    flow_problem,
)
from services.controller.position_estimate import PositionEstimator
from services.controller.velocity_estimate import VelocityConfig, VelocityEstimator, world_acceleration

# Event levels of rig_msgs/Event.
DEBUG, INFO, WARN, ERROR = 10, 20, 30, 40

FIG1_DECK_ACCEL = sine_deck_accel_bound(0.1, 0.3)  # (m/s^2) |zG''|max of the Fig 1 deck, 0.355
OPERATOR_COMMANDS = ("start", "land", "hover", "abort", "resume", "set")
SETTABLE = ("k", "ki", "kp", "omega_star")
GATE_MIN_HEIGHT = 0.05  # (m) the spike gate's predicted flow uses at least this height


@dataclass(frozen=True)
class ControllerConfig:
    """Static configuration. Units: kg, m/s^2, N, s, rad, 1/s."""

    # Schema fields (rig/config_schema.py holds their docs and ranges; defaults equal the schema's).
    mass: float = schema_field("vehicle", 0.85)  # (kg) m, the paper's X4-flyer
    gravity: float = schema_field("vehicle", 9.81)  # (m/s^2) g
    rate_hz: float = schema_field("controller", 15.0)  # (Hz) controller rate, the experiment's outer loop
    autostart: bool = schema_field("controller", True)  # fire "start" at the first step with healthy flow
    yaw: float = schema_field("controller", 0.0)  # (radians) yaw held
    # Hover, eq 8. Damping rate of the velocity loop kP/(m d): 3.5 1/s at d = 1 m, 1.2 1/s at 3 m;
    # kP dt/(m d) = 0.24 at d = 1 m and 15 Hz (sampled-loop bound 2). Damping ratio
    # kP / (2 sqrt(kI m d)): 1.33 at d = 1 m, 0.77 at d = 3 m.
    kp: float = schema_field("controller.hover", 3.0)  # (N s) k_P
    ki: float = schema_field("controller.hover", 1.5)  # (N) k_I; d_inf = d0 exp(-Δz/kI) (eq 11)
    integral_bound: float = schema_field("controller.hover", 3.0)  # (N) anti-windup bound on |kI ∫w| per axis
    # Landing, eq 25-26 (the paper's Fig 1 values are the preset rig.presets.FIG1).
    k: float = schema_field("controller.landing", 6.0)  # (1/s) k of eq 25
    omega_star: float = schema_field("controller.landing", 0.3)  # (1/s) ω* of eq 25
    disturbance_bound: float = schema_field("controller.landing", 0.5)  # (N) |Δz|max of eq 26
    # Final approach: below final_height (estimated, gamma h0 of eq 35) the vertical law hands over
    # to a slow descent, as flow-landing autopilots do once the divergence loop nears its delay
    # limit (docs/theory.md). 0 = off. Its thrust u_z = m g (1 - final_descent_fraction)
    # + m final_speed_gain w_z h_est is a speed loop on the estimated descent rate w_z h_est, whose
    # gain, unlike eq 25's k / h, does not grow as h shrinks; it settles at
    # g final_descent_fraction / final_speed_gain (0.15 m/s by default). Gain 0: open loop.
    final_height: float = schema_field("controller.landing", 0.25)  # (m)
    final_descent_fraction: float = schema_field("controller.landing", 0.06)
    final_speed_gain: float = schema_field("controller.landing", 4.0)  # (1/s)
    # Delay margin (delay_margin.py, docs/theory.md T5, T12): the final approach begins above
    # safety * 2 k τ / π for the measured loop delay τ, and the lateral k_P term is scaled below the
    # lateral margin height. Off: the paper's laws as they are (lockstep experiments).
    delay_margin_safety: float = schema_field("controller.landing", 1.5)  # (1) factor on the margin heights
    delay_margin_window: float = schema_field("controller.landing", 3.0)  # (s) window of the flow-age quantile
    attitude_lag: float = schema_field("controller.landing", 0.07)  # (s) attitude loop lag added to τ laterally
    # Thrust vector limits.
    max_thrust: float = schema_field("controller.limits", 18.0)  # (N) max |u|
    min_thrust_z: float = schema_field("controller.limits", 1.0)  # (N) min u_z
    max_tilt_deg: float = schema_field("controller.limits", 30.0)  # (deg)
    # Failsafe.
    stale_periods: int = schema_field("controller.failsafe", 5)  # flow silent this many periods -> failsafe
    min_quality: float = schema_field("controller.failsafe", 0.2)  # flow quality below this -> failsafe
    max_age: float = schema_field("controller.failsafe", 0.5)  # (s) t - stamp above this -> failsafe; 0 = off
    behaviour: str = schema_field("controller.failsafe", "land")  # land (land_failsafe.py), descend, hold, climb
    descent_fraction: float = schema_field("controller.failsafe", 0.05)  # descend: u_z = m g (1 - f)
    climb_fraction: float = schema_field("controller.failsafe", 0.05)  # climb: u_z = m g (1 + f)
    auto_resume: bool = schema_field("controller.failsafe", True)  # failsafe -> the phase it left
    resume_samples: int = schema_field("controller.failsafe", 3)  # consecutive consistent healthy samples
    imu_timeout: float = schema_field("controller.failsafe", 0.5)  # (s) then the estimate runs on thrust
    land_failsafe: LandFailsafeConfig = field(default_factory=LandFailsafeConfig, metadata=NESTED)
    gate: FlowGateConfig = field(default_factory=FlowGateConfig, metadata=NESTED)  # innovation gate on each sample
    velocity: VelocityConfig = field(default_factory=VelocityConfig, metadata=NESTED)  # IMU + flow velocity estimate
    # Abort: eq 25 with set-point -abort_omega for abort_duration, then hover.
    abort_omega: float = schema_field("controller.abort", 0.5, prefix="abort_")  # (1/s)
    abort_duration: float = schema_field("controller.abort", 2.0, prefix="abort_")  # (s) h grows ~exp(ω d)
    # Self-induced oscillation detector (de Croon 2016).
    oscillation_enabled: bool = schema_field("controller.oscillation", False, prefix="oscillation_")
    oscillation_window: float = schema_field("controller.oscillation", 1.0, prefix="oscillation_")  # (s)
    oscillation_threshold: float = schema_field("controller.oscillation", 0.5, prefix="oscillation_")  # (N/s)
    oscillation_trigger_final: bool = schema_field("controller.oscillation", False, prefix="oscillation_")
    # Run-time fields: the node derives them from the config (node.py); the defaults are what it
    # derives from the schema defaults (a test checks).
    deck_accel_bound: float = 0.0  # (m/s^2) |zG''|max of eq 26, updated from DeckInfo
    delay_margin: bool = False  # controller.landing.delay_margin resolved (auto: on in real time)
    touchdown_thrust: float = 0.0  # (N) u_z after contact (limits not applied)
    # Position estimate eq 34: initial relative position ξ~0 (z = -h0) and height h0.
    h0: float = 2.0  # (m)
    xi0: Vec3 = (0.0, 0.0, -2.0)  # (m, world NED)
    land_at: float | None = 5.0  # (s) fire "land" at the first hover step with t >= land_at

    def __post_init__(self) -> None:
        positive = ("mass", "gravity", "kp", "ki", "integral_bound", "k", "omega_star", "rate_hz", "h0",
                    "abort_omega", "abort_duration", "oscillation_window", "oscillation_threshold",
                    "delay_margin_window")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value!r}")
        if not (math.isfinite(self.delay_margin_safety) and self.delay_margin_safety >= 1.0):
            raise ValueError(f"delay_margin_safety must be finite and >= 1, got {self.delay_margin_safety!r}")
        for name in ("disturbance_bound", "deck_accel_bound", "touchdown_thrust", "attitude_lag"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not (isinstance(self.resume_samples, int) and self.resume_samples >= 1):
            raise ValueError(f"resume_samples must be an integer >= 1, got {self.resume_samples!r}")
        if not self.imu_timeout > 0.0:
            raise ValueError(f"imu_timeout must be positive, got {self.imu_timeout!r}")
        if not (isinstance(self.stale_periods, int) and self.stale_periods >= 1):
            raise ValueError(f"stale_periods must be an integer >= 1, got {self.stale_periods!r}")
        if not 0.0 <= self.min_quality <= 1.0:
            raise ValueError(f"min_quality must be in [0, 1], got {self.min_quality!r}")
        if not self.max_age >= 0.0:
            raise ValueError(f"max_age must be >= 0 (0 = off), got {self.max_age!r}")
        if self.behaviour not in tuple(FailsafeBehaviour):
            raise ValueError(f"behaviour must be one of {', '.join(FailsafeBehaviour)}, got {self.behaviour!r}")
        if not (math.isfinite(self.final_height) and self.final_height >= 0.0):
            raise ValueError(f"final_height must be finite and >= 0, got {self.final_height!r}")
        if not (math.isfinite(self.final_speed_gain) and self.final_speed_gain >= 0.0):
            raise ValueError(f"final_speed_gain must be finite and >= 0, got {self.final_speed_gain!r}")
        for name in ("descent_fraction", "climb_fraction", "final_descent_fraction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)!r}")
        limits = self.limits  # validates the limits
        if not limits.min_thrust_z < self.mass * self.gravity < limits.max_thrust:
            raise ValueError("hover thrust m g must lie strictly between min_thrust_z and max_thrust")
        object.__setattr__(self, "xi0", vec3(self.xi0))

    @property
    def limits(self) -> ThrustLimits:
        return ThrustLimits(max_thrust=self.max_thrust, min_thrust_z=self.min_thrust_z,
                            max_tilt=math.radians(self.max_tilt_deg))

    @property
    def period(self) -> float:
        """(s) controller period 1 / rate_hz."""
        return 1.0 / self.rate_hz

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> ControllerConfig:
        """Build from a flat mapping of field names; unknown keys raise ValueError naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown controller config key(s): {', '.join(unknown)}")
        return cls(**dict(values))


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


def parse_key_values(args: Sequence[str]) -> dict[str, str]:
    """GroundCommand.args ["KEY=VALUE", ...] as a dict; raises ValueError on an item without '='."""
    out: dict[str, str] = {}
    for item in args:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"argument {item!r} is not KEY=VALUE")
        out[key.strip()] = value.strip()
    return out


class Controller:
    """Hover/landing controller on the inertial average optical flow (see module doc for the wiring)."""

    def __init__(self, config: ControllerConfig | None = None) -> None:
        cfg = config if config is not None else ControllerConfig()
        self._cfg = cfg
        self._hover = HoverPI(cfg.mass, cfg.gravity, cfg.kp, cfg.ki, cfg.integral_bound, cfg.limits,
                              max_gap=cfg.stale_periods * cfg.period)
        self._landing = LandingLaw(self._hover, cfg.k, cfg.omega_star)
        self._phases = PhaseMachine()
        self._estimator = PositionEstimator(cfg.xi0, cfg.h0)
        self._velocity = VelocityEstimator(cfg.velocity)
        self._gate = FlowGate(cfg.gate)
        self._land = LandFailsafe(cfg.land_failsafe)
        self._left: Phase = Phase.HOVER  # phase the failsafe was entered from
        self._recovery = 0  # consecutive consistent healthy samples seen in failsafe
        self._imu_t: float | None = None  # receive time of the last IMU sample
        self._failsafe_end: float | None = None  # time the last failsafe ended
        self._osc = OscillationDetector(cfg.oscillation_window, cfg.oscillation_threshold)
        self._margin = DelayMargin(cfg.period, cfg.delay_margin_window, cfg.delay_margin_safety, cfg.attitude_lag)
        self._flow: FlowSample | None = None
        self._deck_accel_bound = cfg.deck_accel_bound
        self._cond = self._check()
        self._gain_ok_reported: bool | None = None
        self._events: list[ControllerEvent] = []
        self._t = 0.0
        self._last_u: Vec3 | None = None
        self._u_out: Vec3 | None = None  # last command of any phase
        self._osc_stamp: float | None = None
        self._autostarted = False
        self._land_done = False
        self._final = False

    # -- read-only state -------------------------------------------------------------------------------
    @property
    def config(self) -> ControllerConfig:
        return self._cfg

    @property
    def phase(self) -> Phase:
        return self._phases.phase

    @property
    def transitions(self) -> tuple[Transition, ...]:
        """All phase transitions so far (time, from_phase, to_phase, reason)."""
        return self._phases.transitions

    @property
    def gain_condition(self) -> GainCondition:
        return self._cond

    @property
    def gains(self) -> dict[str, float]:
        """Gains in force (config values until changed by `set`)."""
        return {"kp": self._hover.kp, "ki": self._hover.ki, "k": self._landing.k,
                "omega_star": self._landing.omega_star}

    @property
    def hover_law(self) -> HoverPI:
        return self._hover

    @property
    def estimator(self) -> PositionEstimator:
        return self._estimator

    @property
    def delay_margin(self) -> DelayMargin:
        return self._margin

    @property
    def velocity_estimator(self) -> VelocityEstimator:
        return self._velocity

    @property
    def gate(self) -> FlowGate:
        return self._gate

    @property
    def disturbance_estimate(self) -> Vec3:
        """Δ (N, world NED) as the hover integral has it: kI ∫w of eq 8."""
        return self._hover.integral_term

    def pop_events(self) -> list[ControllerEvent]:
        """Events not yet returned (by a step or a previous pop)."""
        out, self._events = self._events, []
        return out

    def flow_problem(self, t: float) -> str:
        """"" when the latest flow sample is usable at time t, else the reason."""
        c = self._cfg
        return (flow_problem(self._flow, t, c.stale_periods * c.period, c.min_quality, c.max_age or math.inf)
                or self._gate.problem)

    # -- inputs ----------------------------------------------------------------------------------------
    def on_flow(self, t: float, w: Sequence[float], quality: float = 1.0, status: int = STATUS_OK,
                stamp: float | None = None) -> None:
        """Store the latest flow sample (t: receive time, stamp: exposure time, default t).

        Samples with an older stamp than the stored one are ignored. A healthy sample (status !=
        failed, quality >= min_quality) passes the innovation gate (flow_gate.py) or is dropped as
        if it had not arrived; an accepted one feeds eq 34 and the velocity estimate. In failsafe,
        healthy samples count towards the resume when each agrees with the one before.
        """
        stamp = t if stamp is None else stamp
        if self._flow is not None and stamp < self._flow.stamp:
            return
        sample = FlowSample(t_received=t, stamp=stamp, w=vec3(w), quality=float(quality), status=int(status))
        if sample.status == STATUS_FAILED or not sample.quality >= self._cfg.min_quality:
            self._flow = sample  # unusable: the failsafe takes over (flow_problem)
            self._recovery = 0
            return
        predicted = self._predicted_flow(stamp)
        if self.phase is Phase.FAILSAFE:
            consistent = (self._recovery > 0 and predicted is not None
                          and self._gate.innovation(sample.w, predicted) <= self._cfg.gate.gate)
            self._recovery = self._recovery + 1 if consistent else 1
            self._flow = sample
            h = self._estimator.height
            self._velocity.anchor_relative(stamp, tuple(c * h for c in sample.w))
            return
        if predicted is not None and self.phase in FLOW_PHASES and not self._gate.check(sample.w, predicted):
            if self._gate.consecutive == 1:
                self._emit(t, WARN, "flow.rejected",
                           f"flow sample rejected by the innovation gate: |w - w_predicted| = "
                           f"{self._gate.last_innovation:.2f} > {self._cfg.gate.gate:.2f} 1/s",
                           {"w": " ".join(f"{c:.3f}" for c in sample.w),
                            "predicted": " ".join(f"{c:.3f}" for c in predicted)})
            return
        self._flow = sample
        self._estimator.update(stamp, sample.w)
        h = self._estimator.height
        self._velocity.correct(stamp, tuple(c * h for c in sample.w))  # w h = relative velocity, eq 23

    def on_imu(self, t: float, stamp: float, specific_force: Sequence[float],
               orientation: Sequence[float]) -> None:
        """An IMU sample: specific force (m/s^2, body FRD) and orientation (x, y, z, w), body -> world,
        at `stamp`; it drives the velocity estimate between flow samples."""
        self._velocity.propagate(stamp, world_acceleration(specific_force, orientation, self._cfg.gravity))
        self._imu_t = t

    def on_contact(self, t: float) -> tuple[bool, str]:
        """Contact with the deck reported: any airborne phase -> touchdown."""
        return self._fire("contact", t, f"contact reported in phase {self.phase}")

    def set_deck_bound(self, max_vertical_acceleration: float, t: float | None = None) -> GainCondition:
        """Update |zG''|max (m/s^2, from DeckInfo) and recompute eq 26."""
        a = float(max_vertical_acceleration)
        if not (math.isfinite(a) and a >= 0.0):
            raise ValueError(f"max_vertical_acceleration must be finite and >= 0, got {a}")
        self._deck_accel_bound = a
        self._cond = self._check()
        self._report_gain(self._t if t is None else t)
        return self._cond

    def reset_position_estimate(self, xi0: Sequence[float] | None = None, h0: float | None = None) -> None:
        """Restart eq 34 at the next flow sample from ξ~0 and h0 (default: the configured ones)."""
        self._estimator.reset(xi0 if xi0 is not None else self._cfg.xi0,
                              h0 if h0 is not None else self._cfg.h0)

    def command(self, name: str, args: Mapping[str, str] | None = None,
                t: float | None = None) -> tuple[bool, str]:
        """Operator command: start, land, hover, abort, resume (no arguments) or set KEY=VALUE...

        set accepts kp, ki, k, omega_star (positive, finite), all or nothing. t defaults to the
        last step time. Returns (accepted, message).
        """
        args = dict(args or {})
        t = self._t if t is None else t
        if name == "set":
            return self._set(args, t)
        if name not in OPERATOR_COMMANDS:
            return False, f"unknown command {name!r} (expected one of: {', '.join(OPERATOR_COMMANDS)})"
        if args:
            keys = ", ".join(sorted(args))
            return False, f"{name} refused: unexpected argument(s) {keys} ({name} takes none)"
        return self._fire(name, t, f"operator {name}")

    # -- step ------------------------------------------------------------------------------------------
    def step(self, t: float) -> StepOutput:
        """One control step at time t (call at config.rate_hz): phase logic, then the law of the phase."""
        cfg = self._cfg
        self._t = t
        # Scenario events: a refusal is not logged and is retried at the next step.
        if cfg.autostart and not self._autostarted and self.phase is Phase.IDLE:
            self._fire("start", t, "scenario autostart")
        if (cfg.land_at is not None and not self._land_done and t >= cfg.land_at
                and self.phase is Phase.HOVER):
            self._fire("land", t, f"scenario land_at={cfg.land_at:g} s")
        if self.phase is Phase.ABORT and t - self._phases.entered_at >= cfg.abort_duration - 1e-9:
            self._fire("abort_done", t, f"climb-away lasted {cfg.abort_duration:g} s")
        model = self._imu_t is None or t - self._imu_t > cfg.imu_timeout
        if model:
            self._velocity.propagate(t, self._model_acceleration())  # no IMU: the thrust model
        if self.phase is Phase.FAILSAFE:
            self._estimator.coast(t, self._velocity.displacement)  # eq 34 through the gap
        problem = self.flow_problem(t)
        if problem and self.phase in FLOW_PHASES:
            self._fire("failsafe", t, problem)
            self._estimator.coast(t, self._velocity.displacement)
        elif (not problem and cfg.auto_resume and self.phase is Phase.FAILSAFE
              and self._recovery >= cfg.resume_samples):
            reason = f"flow healthy again ({self._recovery} consistent samples, auto-resume)"
            self._fire("resume_landing" if self._left is Phase.LANDING else "resume", t, reason)

        phase = self.phase
        sample = self._flow
        w_set = ZERO3
        if phase in FLOW_PHASES:
            assert sample is not None
            self._margin.observe(t, sample.stamp)
            if phase is Phase.HOVER:
                u = self._hover.update(sample.w, sample.stamp).u  # eq 8
            elif phase is Phase.LANDING:
                u = self._landing.update(self._lateral_margin(sample.w), sample.stamp).u  # eq 25 + eq 8 lateral
                w_set = (0.0, 0.0, self._landing.omega_star)
                if not self._final and self._final_due():
                    self._final = True
                    m = self._margin
                    self._emit(t, INFO, "landing.final_approach",
                               f"final approach at estimated h = {self._estimator.height:.3f} m",
                               {"h_est": f"{self._estimator.height:.4f}", "tau": f"{m.tau:.4f}",
                                "margin_height": f"{m.final_height(self._landing.k):.4f}"}
                               if cfg.delay_margin else None)
                if self._final:
                    u = cfg.limits.apply((u[0], u[1], self._final_thrust(sample.w[2])))
            else:
                u = self._landing.update(sample.w, sample.stamp, omega_star=-cfg.abort_omega).u  # eq 25
                w_set = (0.0, 0.0, -cfg.abort_omega)
            self._last_u = u
            if cfg.oscillation_enabled and sample.stamp != self._osc_stamp:
                self._osc.push(sample.stamp, u[2], sample.w[2])
                self._osc_stamp = sample.stamp
        elif phase is Phase.FAILSAFE and cfg.behaviour == FailsafeBehaviour.LAND:
            u = self._land.command(t, self._velocity.velocity_at(t), self._estimator.height,
                                   self.disturbance_estimate, cfg.mass, cfg.gravity, cfg.limits)
        elif phase is Phase.FAILSAFE:
            u = failsafe_command(cfg.behaviour, self._last_u, cfg.mass, cfg.gravity, cfg.limits,
                                 cfg.descent_fraction, cfg.climb_fraction)
        elif phase is Phase.TOUCHDOWN:
            u = (0.0, 0.0, cfg.touchdown_thrust)
        else:  # idle: open-loop hover feed-forward m g e3
            u = cfg.limits.apply((0.0, 0.0, cfg.mass * cfg.gravity))

        self._u_out = u
        if model:
            self._velocity.hold_acceleration(self._model_acceleration())  # until the next step
        thrust, attitude = thrust_to_attitude(u, cfg.yaw)
        self._report_gain(t)
        status = self._status(t, phase, problem, w_set, u)
        return StepOutput(t=t, u=u, thrust=thrust, attitude=attitude, yaw=cfg.yaw,
                          input_stamp=status.input_stamp, phase=phase, status=status,
                          events=tuple(self.pop_events()))

    # -- internals -------------------------------------------------------------------------------------
    def _model_acceleration(self) -> Vec3:
        """a = g e3 + (Δ - u) / m (eq 5) for the last command u and the hover integral's Δ."""
        cfg = self._cfg
        u = self._u_out if self._u_out is not None else (0.0, 0.0, cfg.mass * cfg.gravity)
        d = self.disturbance_estimate
        return ((d[0] - u[0]) / cfg.mass, (d[1] - u[1]) / cfg.mass, cfg.gravity + (d[2] - u[2]) / cfg.mass)

    def _predicted_flow(self, stamp: float) -> Vec3 | None:
        """ŵ = r(s) / h_pred: the flow the velocity estimate expects at exposure time s (flow_gate.py),
        h_pred being eq 35's h_est carried to s on r; None before the estimates have started."""
        if not (self._velocity.started and self._estimator.started):
            return None
        r = self._velocity.relative_at(stamp)
        h = self._estimator.height
        t_est = self._estimator.time
        if t_est is not None and stamp > t_est:
            h -= self._velocity.displacement(t_est, stamp, coasting=False)[2]  # hdot = -r_z, eq 23
        # Floor: an h_est carried too low by a failsafe must not inflate the IMU's part of ŵ.
        h = max(h, GATE_MIN_HEIGHT)
        return (r[0] / h, r[1] / h, r[2] / h)

    def _final_thrust(self, w_z: float) -> float:
        """u_z of the final approach: m g less the deficit m g f, plus the speed term m k_f (w_z h_est)."""
        cfg = self._cfg
        f, k_f = cfg.final_descent_fraction, cfg.final_speed_gain
        if cfg.delay_margin:
            f, k_f = self._margin.final_gains(f, k_f)
        descent_rate = w_z * self._estimator.height  # -hdot = w_z h (eq 23), h from eq 35
        return cfg.mass * (cfg.gravity * (1.0 - f) + k_f * descent_rate)

    def _lateral_margin(self, w: Vec3) -> Vec3:
        """w for eq 8's lateral terms: the k_P term scaled below the lateral margin height, where the
        lateral integral is held (delay_margin.py)."""
        if not self._cfg.delay_margin:
            return w
        s = self._margin.lateral_scale(self._estimator.height, self._hover.kp, self._cfg.mass)
        if s >= 1.0:
            return w
        self._hover.freeze("xy")  # until the next phase change (_enter)
        return (s * w[0], s * w[1], w[2])

    def _final_due(self) -> bool:
        cfg = self._cfg
        if self._flow is None or not self._flow.w[2] > 0.0:
            # Only while descending (w_z = -hdot/h > 0): entered during an upward kick of the landing
            # loop's oscillation near the deck, the open-loop descent starts from the top of the kick.
            return False
        if cfg.final_height > 0.0 and self._estimator.height < cfg.final_height:
            return True
        if cfg.delay_margin and self._estimator.height < self._margin.final_height(self._landing.k):
            return True
        return cfg.oscillation_trigger_final and cfg.oscillation_enabled and self._osc.detected

    def _check(self) -> GainCondition:
        return check_gain(self._landing.k, self._landing.omega_star, self._cfg.mass,
                          self._cfg.disturbance_bound, self._deck_accel_bound)  # eq 26

    def _report_gain(self, t: float) -> None:
        ok = self._cond.ok
        if ok == self._gain_ok_reported or (self._gain_ok_reported is None and ok):
            self._gain_ok_reported = ok
            return
        self._gain_ok_reported = ok
        c = self._cond
        data = {"k": f"{c.k:g}", "k_min": f"{c.k_min:g}", "margin": f"{c.margin:g}"}
        if ok:
            self._emit(t, INFO, "gain.condition", f"landing gain condition eq 26 holds again "
                       f"(margin {self._cond.margin:.2f})", data)
        else:
            self._emit(t, WARN, "gain.condition", gain_warning(self._cond, self._landing.omega_star), data)

    def _emit(self, t: float, level: int, code: str, text: str, data: dict[str, str] | None = None) -> None:
        self._events.append(ControllerEvent(time=t, level=level, code=code, text=text, data=data or {}))

    def _fire(self, event: str, t: float, reason: str) -> tuple[bool, str]:
        problem = self.flow_problem(t) if event in NEEDS_FLOW else ""
        before = self.phase
        ok, message = self._phases.fire(event, t, reason, problem)
        if not ok:
            return ok, message
        self._enter(before, self.phase, t)
        rec = self._phases.transitions[-1]
        level = WARN if rec.to_phase in (Phase.FAILSAFE, Phase.ABORT) else INFO
        self._emit(t, level, rec.code, message,
                   {"from": str(rec.from_phase), "to": str(rec.to_phase), "reason": rec.reason})
        return ok, message

    def _enter(self, before: Phase, phase: Phase, t: float) -> None:
        """Side effects of entering a phase (integral handling, failsafe state)."""
        self._osc.reset()
        self._osc_stamp = None
        self._final = False
        if phase is Phase.HOVER:
            if before is Phase.IDLE:
                self._hover.reset()  # ∫_0^t of eq 8 starts at the start of hover
                self._autostarted = True
            self._hover.unfreeze()
        elif phase in (Phase.LANDING, Phase.ABORT):
            self._hover.unfreeze("xy")
            self._hover.freeze("z")  # eq 25 has no integral: vertical integral frozen, kept for hover
            if phase is Phase.LANDING:
                self._land_done = True
        else:  # failsafe, touchdown: no flow law, hold the integral, do not integrate across the gap
            self._hover.freeze()
            self._hover.restart_sampling()
        if phase is Phase.FAILSAFE:
            self._left = before
            self._recovery = 0
            self._gate.reset()
            again = self._failsafe_end is not None and t - self._failsafe_end < REENTRY
            self._land.start(t, hold=not again)
        elif before is Phase.FAILSAFE:
            self._failsafe_end = t

    def _set(self, args: dict[str, str], t: float) -> tuple[bool, str]:
        allowed = ", ".join(SETTABLE)
        if not args:
            return False, f"set refused: no KEY=VALUE given (allowed: {allowed})"
        unknown = sorted(k for k in args if k not in SETTABLE)
        if unknown:
            return False, f"set refused: unknown key(s) {', '.join(unknown)} (allowed: {allowed})"
        values: dict[str, float] = {}
        for key in sorted(args):
            text = args[key]
            try:
                value = float(text)
            except (TypeError, ValueError):
                return False, f"set refused: {key}={text!r} is not a number"
            if not (math.isfinite(value) and value > 0.0):
                return False, f"set refused: {key} must be positive and finite, got {text!r}"
            values[key] = value
        self._hover.set_gains(kp=values.get("kp"), ki=values.get("ki"))
        self._landing.set_gains(k=values.get("k"), omega_star=values.get("omega_star"))
        self._cond = self._check()
        applied = " ".join(f"{k}={v:g}" for k, v in values.items())
        self._emit(t, INFO, "param.set", f"set {applied}", {k: f"{v:g}" for k, v in values.items()})
        self._report_gain(t)
        message = f"set {applied}; eq 26: k_min={self._cond.k_min:.3g}, margin {self._cond.margin:.2f}"
        warning = gain_warning(self._cond, self._landing.omega_star)
        return True, message + (f"; WARNING {warning}" if warning else "")

    def _status(self, t: float, phase: Phase, problem: str, w_set: Vec3, u: Vec3) -> ControllerStatus:
        sample = self._flow
        alarms = []
        if phase is Phase.FAILSAFE and problem:
            alarms.append(problem)
        if phase is Phase.FAILSAFE and self._cfg.behaviour == FailsafeBehaviour.LAND:
            alarms.append(f"failsafe {self._land.stage(t)} at {self._land.speed_setpoint:.2f} m/s "
                          f"(h_est {self._estimator.height:.2f} m)")
        if not self._cond.ok:
            alarms.append(gain_warning(self._cond, self._landing.omega_star))
        osc_metric = self._osc.metric if self._cfg.oscillation_enabled else 0.0
        osc = self._cfg.oscillation_enabled and self._osc.detected
        if osc:
            alarms.append(f"self-induced oscillation detected (metric {osc_metric:.2f})")
        if self._final and phase is Phase.LANDING:
            alarms.append("final approach")
        g = self._cond
        return ControllerStatus(
            stamp=t,
            input_stamp=sample.stamp if sample is not None else None,
            phase=str(phase),
            alarm="; ".join(alarms),
            w_setpoint=w_set,
            w_measured=sample.w if sample is not None else ZERO3,
            integral=self._hover.integral,
            u=u,
            position_estimate=self._estimator.position,
            gamma=self._estimator.gamma,
            kp=self._hover.kp,
            ki=self._hover.ki,
            k=self._landing.k,
            omega_star=self._landing.omega_star,
            k_min=g.k_min,
            gain_margin=g.margin,
            flow_age=t - sample.stamp if sample is not None else math.nan,
            oscillation_metric=osc_metric,
            oscillation_detected=osc,
        )
