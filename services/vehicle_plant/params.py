"""The plant's parameters (the vehicle.* schema fields, rig/config_schema.py; defaults equal the schema's)
and the thrust command it applies: u limited to what the vehicle can produce, split into (T, R_d)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

from protocol.frames import thrust_to_attitude
from protocol.schema_fields import schema_field

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]

MIN_STEP_HZ = 100.0


@dataclass(frozen=True)
class PlantParams:
    # Schema fields (vehicle.*, rig/config_schema.py; defaults equal the schema's).
    mass: float = schema_field("vehicle", 0.85)  # kg, identified on the CEA X4-flyer (Section V)
    gravity: float = schema_field("vehicle", 9.81)  # m/s^2
    inertia: Vec3 = schema_field("vehicle", (0.0082, 0.0082, 0.0149))  # kg m^2, principal axes = body axes
    step_hz: float = schema_field("vehicle", 240.0)  # internal RK4 rate, >= MIN_STEP_HZ
    model: Literal["rigid", "translational"] = schema_field("vehicle", "rigid")
    thrust_min: float = schema_field("vehicle", 0.0)  # N
    thrust_max: float = schema_field("vehicle", 20.0)  # N, about 2.4 m g
    max_tilt_deg: float = schema_field("vehicle", 35.0)  # deg, between the body z axis and the vertical
    attitude_wn: float = schema_field("vehicle", 25.0)  # rad/s; 0 disables the attitude loop (torque-free body)
    attitude_zeta: float = schema_field("vehicle", 0.9)  # damping of the attitude loop
    gear_height: float = schema_field("vehicle", 0.05)  # m, landing gear bottom below the centre of mass
    torque_max: Vec3 | None = None  # N m per body axis, None = unlimited
    # Before the first set_command: True applies u = m g e3 (hover thrust, Delta not compensated),
    # False applies no thrust at all (free fall).
    hold_until_first_command: bool = True

    def __post_init__(self) -> None:
        if self.step_hz < MIN_STEP_HZ:
            raise ValueError(f"step_hz must be >= {MIN_STEP_HZ:g} Hz, got {self.step_hz:g}")
        if self.model not in ("rigid", "translational"):
            raise ValueError(f"unknown model {self.model!r}")
        if self.mass <= 0.0 or self.gravity < 0.0 or min(self.inertia) <= 0.0:
            raise ValueError("mass and inertia must be > 0, gravity >= 0")
        if not 0.0 <= self.thrust_min < self.thrust_max:
            raise ValueError("need 0 <= thrust_min < thrust_max")
        if not 0.0 < self.max_tilt_deg < 90.0:
            raise ValueError("max_tilt_deg must be in (0, 90)")
        object.__setattr__(self, "inertia", tuple(self.inertia))
        if self.attitude_wn < 0.0 or self.attitude_zeta < 0.0 or self.gear_height < 0.0:
            raise ValueError("attitude gains and gear_height must be >= 0")
        if self.torque_max is not None and min(self.torque_max) <= 0.0:
            raise ValueError("torque_max must be > 0")
        # Fastest pole of the attitude loop; RK4 is stable for |lambda| h below about 2.8.
        wn, zeta = self.attitude_wn, self.attitude_zeta
        lam = wn * (zeta + math.sqrt(zeta * zeta - 1.0)) if zeta > 1.0 else wn
        if self.model == "rigid" and lam / self.step_hz > 2.0:
            raise ValueError(f"attitude loop pole {lam:g} rad/s too fast for step_hz {self.step_hz:g}")

    @property
    def max_tilt(self) -> float:
        """(rad) max_tilt_deg."""
        return math.radians(self.max_tilt_deg)


class AppliedCommand(NamedTuple):
    requested: Vec3  # u as given to set_command (N, world NED)
    u: Vec3  # u after tilt and thrust limits: the T_d R_d e3 actually applied
    thrust: float  # T_d = |u| (N)
    attitude: Quat  # R_d, body -> world
    yaw: float  # rad


def limit_thrust_vector(u: Vec3, params: PlantParams) -> Vec3:
    """Project u onto what the vehicle can produce.

    Tilt first, keeping the vertical component (altitude has priority over lateral motion), then
    the magnitude to [thrust_min, thrust_max] along the resulting direction. A u that does not
    point up (u_z <= 0: the rotors cannot pull down) gives thrust_min with the body level.
    """
    ux, uy, uz = u
    if uz <= 0.0:
        return (0.0, 0.0, params.thrust_min)
    horizontal = math.hypot(ux, uy)
    horizontal_max = uz * math.tan(params.max_tilt)
    if horizontal > horizontal_max:
        k = horizontal_max / horizontal
        ux, uy = ux * k, uy * k
    thrust = math.sqrt(ux * ux + uy * uy + uz * uz)
    if thrust > params.thrust_max:
        k = params.thrust_max / thrust
    elif thrust < params.thrust_min:
        k = params.thrust_min / thrust
    else:
        return (ux, uy, uz)
    return (ux * k, uy * k, uz * k)


def applied_command(u: Vec3, yaw: float, params: PlantParams) -> AppliedCommand:
    u_applied = limit_thrust_vector(u, params)
    thrust, attitude = thrust_to_attitude(u_applied, yaw)
    return AppliedCommand((float(u[0]), float(u[1]), float(u[2])), u_applied, thrust, attitude, yaw)
