"""The controller's static configuration: its schema fields (rig/config_schema.py holds their docs and
ranges), the sections nested in it, and the run-time fields the node derives (node.py)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from protocol.schema_fields import NESTED, schema_field
from services.controller.flow_gate import FlowGateConfig
from services.controller.hover import ThrustLimits, Vec3, vec3
from services.controller.land_failsafe import LandFailsafeConfig
from services.controller.phases import FailsafeBehaviour
from services.controller.velocity_estimate import VelocityConfig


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

