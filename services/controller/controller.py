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

import math
from collections.abc import Mapping, Sequence

from protocol.frames import thrust_to_attitude
from services.controller.commands import OPERATOR_COMMANDS, parse_gains
from services.controller.config import ControllerConfig
from services.controller.delay_margin import DelayMargin
from services.controller.flow_gate import FlowGate
from services.controller.gain_condition import GainCondition, check_gain, gain_warning
from services.controller.hover import ZERO3, HoverPI, Vec3, vec3
from services.controller.land_failsafe import REENTRY, LandFailsafe
from services.controller.landing import LandingLaw
from services.controller.oscillation import OscillationDetector
from services.controller.outputs import INFO, WARN, ControllerEvent, ControllerStatus, StepOutput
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
from services.controller.velocity_estimate import VelocityEstimator, world_acceleration

GATE_MIN_HEIGHT = 0.05  # (m) the spike gate's predicted flow uses at least this height
# (m/s) In the final approach a sample whose relative speed |w_z| h_est is below this is the deck
# stopping the descent, which the IMU's velocity estimate misses (a sample at 100-1000 Hz does not see
# the impact): it passes the innovation gate. A third of the final approach's settled descent (0.15 m/s).
# Its w_z moves u_z by at most m k_f this (0.17 N with the defaults), and its lateral axes are gated as
# any sample's, so no spike gets through.
CONTACT_SPEED = 0.05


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
        self._deck_noted = False  # landing.deck_contact told in this phase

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
        if predicted is not None and self.phase in FLOW_PHASES:
            if not self._gate.check(sample.w, predicted, exempt_z=self._stopped_on_deck(sample.w)):
                if self._gate.consecutive == 1:
                    self._emit(t, WARN, "flow.rejected",
                               f"flow sample rejected by the innovation gate: |w - w_predicted| = "
                               f"{self._gate.last_innovation:.2f} > {self._cfg.gate.gate:.2f} 1/s",
                               {"w": " ".join(f"{c:.3f}" for c in sample.w),
                                "predicted": " ".join(f"{c:.3f}" for c in predicted)})
                return
            if self._gate.last_exempt and not self._deck_noted:
                self._deck_noted = True
                self._emit(t, INFO, "landing.deck_contact",
                           f"the descent stopped at h_est = {self._estimator.height:.3f} m in the final "
                           f"approach (|w - w_predicted| = {self._gate.last_innovation:.2f} 1/s): the deck; "
                           "the flow is taken until the contact is reported")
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

    def _stopped_on_deck(self, w: Vec3) -> bool:
        """The sample says the descent stopped in the final approach: the deck (see CONTACT_SPEED)."""
        return (self._final and self.phase is Phase.LANDING
                and abs(w[2]) * self._estimator.height <= CONTACT_SPEED)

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
        self._deck_noted = False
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
        try:
            values = parse_gains(args)
        except ValueError as refusal:
            return False, str(refusal)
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
