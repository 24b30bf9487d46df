"""The VTOL plant: rigid body of eqs 1-4 with a high-gain attitude loop, or the reduced eq 5.

World NED (gravity +g e3), body FRD, quaternions (x, y, z, w) body -> world. The input is the
thrust vector u = T_d R_d e3 of eq 5 (N, world NED) and a yaw. The plant limits u to what the
vehicle can produce (tilt cone, thrust range), splits it into (T, R_d) with
protocol.frames.thrust_to_attitude, applies T instantly (actuator dynamics neglected, Section II)
and tracks R_d with an inner PD loop on SO(3), the "high gain" orientation controller the paper
assumes. With model="translational" the attitude equals R_d at all times and eq 5 is integrated.

Integration is RK4 at a fixed internal step (PlantParams.step_hz). advance_to(t) takes whole steps
and one shorter last step, so the state is exact at t whatever the caller's period. Plain floats
and unrolled arithmetic: a rigid RK4 step costs about 7 µs in CPython 3.11 (numpy is slower on
3-vectors).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

from protocol.frames import quaternion_to_rotation, thrust_to_attitude
from protocol.schema_fields import schema_field
from services.vehicle_plant.contact import LIFTOFF, TOUCHDOWN, ContactEvent, DeckTrack, first_crossing
from services.vehicle_plant.disturbance import DisturbanceModel

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
# Packed step state: px py pz vx vy vz qx qy qz qw wx wy wz.
_State = tuple[float, float, float, float, float, float, float, float, float, float, float, float, float]
_StepFn = Callable[[_State, float, tuple[float, ...], Vec3, Vec3, Vec3], _State]

MIN_STEP_HZ = 500.0
_ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class PlantParams:
    # Schema fields (vehicle.*, rig/config_schema.py; defaults equal the schema's).
    mass: float = schema_field("vehicle", 0.85)  # kg, identified on the CEA X4-flyer (Section V)
    gravity: float = schema_field("vehicle", 9.81)  # m/s^2
    inertia: Vec3 = schema_field("vehicle", (0.0082, 0.0082, 0.0149))  # kg m^2, principal axes = body axes
    step_hz: float = schema_field("vehicle", 960.0)  # internal RK4 rate, >= 500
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


class PlantState(NamedTuple):
    time: float  # s
    position: Vec3  # xi, m, world NED
    velocity: Vec3  # v, m/s, world NED
    quaternion: Quat  # R, body FRD -> world NED, (x, y, z, w)
    omega: Vec3  # Omega, rad/s, body FRD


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


def _rigid_step(params: PlantParams) -> _StepFn:
    """RK4 step of eqs 1-4 under the inner attitude loop. cmd = (T, R_d row-major)."""
    inv_m = 1.0 / params.mass
    g = params.gravity
    ix, iy, iz = params.inertia
    # (Omega x I Omega) / I per axis, diagonal inertia.
    cx, cy, cz = (iz - iy) / ix, (ix - iz) / iy, (iy - ix) / iz
    wn, zeta = params.attitude_wn, params.attitude_zeta
    kp, kd = wn * wn, 2.0 * zeta * wn
    limited = params.torque_max is not None
    tx, ty, tz = params.torque_max if params.torque_max is not None else (0.0, 0.0, 0.0)
    sqrt = math.sqrt

    def step(
        s: _State, dt: float, cmd: tuple[float, ...], dist0: Vec3, dist_half: Vec3, dist1: Vec3
    ) -> _State:
        px, py, pz, vx, vy, vz, qx, qy, qz, qw, wx, wy, wz = s
        thrust, d00, d01, d02, d10, d11, d12, d20, d21, d22 = cmd

        def rhs(
            qx: float, qy: float, qz: float, qw: float, wx: float, wy: float, wz: float, dist: Vec3
        ) -> tuple[float, ...]:
            # R(q) scaled by 2/|q|^2 so it stays a rotation for the unnormalised RK4 stages.
            k = 2.0 / (qx * qx + qy * qy + qz * qz + qw * qw)
            xx, yy, zz = k * qx * qx, k * qy * qy, k * qz * qz
            xy, xz, yz = k * qx * qy, k * qx * qz, k * qy * qz
            xw, yw, zw = k * qx * qw, k * qy * qw, k * qz * qw
            r00, r01, r02 = 1.0 - yy - zz, xy - zw, xz + yw
            r10, r11, r12 = xy + zw, 1.0 - xx - zz, yz - xw
            r20, r21, r22 = xz - yw, yz + xw, 1.0 - xx - yy
            dx, dy, dz = dist
            ax = (dx - thrust * r02) * inv_m  # eq 2
            ay = (dy - thrust * r12) * inv_m
            az = g + (dz - thrust * r22) * inv_m
            # Attitude error e_R = 1/2 vee(R_d^T R - R^T R_d).
            ex = 0.5 * (d02 * r01 + d12 * r11 + d22 * r21 - d01 * r02 - d11 * r12 - d21 * r22)
            ey = 0.5 * (d00 * r02 + d10 * r12 + d20 * r22 - d02 * r00 - d12 * r10 - d22 * r20)
            ez = 0.5 * (d01 * r00 + d11 * r10 + d21 * r20 - d00 * r01 - d10 * r11 - d20 * r21)
            # Gamma = I (-wn^2 e_R - 2 zeta wn Omega), then eq 4.
            if limited:
                gx = max(-tx, min(tx, -ix * (kp * ex + kd * wx)))
                gy = max(-ty, min(ty, -iy * (kp * ey + kd * wy)))
                gz = max(-tz, min(tz, -iz * (kp * ez + kd * wz)))
                dwx = gx / ix - cx * wy * wz
                dwy = gy / iy - cy * wz * wx
                dwz = gz / iz - cz * wx * wy
            else:
                dwx = -kp * ex - kd * wx - cx * wy * wz  # eq 4
                dwy = -kp * ey - kd * wy - cy * wz * wx
                dwz = -kp * ez - kd * wz - cz * wx * wy
            return (
                ax,
                ay,
                az,
                0.5 * (qw * wx + qy * wz - qz * wy),  # eq 3: q' = 1/2 q (x) (Omega, 0)
                0.5 * (qw * wy + qz * wx - qx * wz),
                0.5 * (qw * wz + qx * wy - qy * wx),
                -0.5 * (qx * wx + qy * wy + qz * wz),
                dwx,
                dwy,
                dwz,
            )

        h2 = 0.5 * dt
        a1x, a1y, a1z, q1x, q1y, q1z, q1w, w1x, w1y, w1z = rhs(qx, qy, qz, qw, wx, wy, wz, dist0)
        a2x, a2y, a2z, q2x, q2y, q2z, q2w, w2x, w2y, w2z = rhs(
            qx + h2 * q1x, qy + h2 * q1y, qz + h2 * q1z, qw + h2 * q1w,
            wx + h2 * w1x, wy + h2 * w1y, wz + h2 * w1z, dist_half,
        )  # fmt: skip
        a3x, a3y, a3z, q3x, q3y, q3z, q3w, w3x, w3y, w3z = rhs(
            qx + h2 * q2x, qy + h2 * q2y, qz + h2 * q2z, qw + h2 * q2w,
            wx + h2 * w2x, wy + h2 * w2y, wz + h2 * w2z, dist_half,
        )  # fmt: skip
        a4x, a4y, a4z, q4x, q4y, q4z, q4w, w4x, w4y, w4z = rhs(
            qx + dt * q3x, qy + dt * q3y, qz + dt * q3z, qw + dt * q3w,
            wx + dt * w3x, wy + dt * w3y, wz + dt * w3z, dist1,
        )  # fmt: skip
        h6 = dt / 6.0
        hh6 = dt * h6
        # xi' = v (eq 1) has no stage of its own: p1 = p + h v + h^2/6 (a1 + a2 + a3).
        px += dt * vx + hh6 * (a1x + a2x + a3x)
        py += dt * vy + hh6 * (a1y + a2y + a3y)
        pz += dt * vz + hh6 * (a1z + a2z + a3z)
        vx += h6 * (a1x + 2.0 * (a2x + a3x) + a4x)
        vy += h6 * (a1y + 2.0 * (a2y + a3y) + a4y)
        vz += h6 * (a1z + 2.0 * (a2z + a3z) + a4z)
        qx += h6 * (q1x + 2.0 * (q2x + q3x) + q4x)
        qy += h6 * (q1y + 2.0 * (q2y + q3y) + q4y)
        qz += h6 * (q1z + 2.0 * (q2z + q3z) + q4z)
        qw += h6 * (q1w + 2.0 * (q2w + q3w) + q4w)
        wx += h6 * (w1x + 2.0 * (w2x + w3x) + w4x)
        wy += h6 * (w1y + 2.0 * (w2y + w3y) + w4y)
        wz += h6 * (w1z + 2.0 * (w2z + w3z) + w4z)
        n = 1.0 / sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        return (px, py, pz, vx, vy, vz, qx * n, qy * n, qz * n, qw * n, wx, wy, wz)

    return step


def _translational_step(params: PlantParams) -> _StepFn:
    """RK4 step of eq 5. cmd = (u_x, u_y, u_z, R_d quaternion); the attitude is set to R_d."""
    inv_m = 1.0 / params.mass
    g = params.gravity

    def step(
        s: _State, dt: float, cmd: tuple[float, ...], dist0: Vec3, dist_half: Vec3, dist1: Vec3
    ) -> _State:
        px, py, pz, vx, vy, vz = s[:6]
        ux, uy, uz, qx, qy, qz, qw = cmd
        a0x, a0y, a0z = (dist0[0] - ux) * inv_m, (dist0[1] - uy) * inv_m, g + (dist0[2] - uz) * inv_m  # eq 5
        ahx, ahy, ahz = (
            (dist_half[0] - ux) * inv_m, (dist_half[1] - uy) * inv_m, g + (dist_half[2] - uz) * inv_m
        )  # fmt: skip
        a1x, a1y, a1z = (dist1[0] - ux) * inv_m, (dist1[1] - uy) * inv_m, g + (dist1[2] - uz) * inv_m
        # RK4 with acceleration independent of the state: stages 2 and 3 coincide.
        h6 = dt / 6.0
        hh6 = dt * h6
        return (
            px + dt * vx + hh6 * (a0x + 2.0 * ahx),
            py + dt * vy + hh6 * (a0y + 2.0 * ahy),
            pz + dt * vz + hh6 * (a0z + 2.0 * ahz),
            vx + h6 * (a0x + 4.0 * ahx + a1x),
            vy + h6 * (a0y + 4.0 * ahy + a1y),
            vz + h6 * (a0z + 4.0 * ahz + a1z),
            qx, qy, qz, qw, 0.0, 0.0, 0.0,
        )  # fmt: skip

    return step


class Plant:
    """The simulated vehicle. All times are simulation seconds.

    Typical loop in a lockstep node: set_deck(...) when a deck state arrives, set_command(u, yaw, t)
    when a thrust command arrives, advance_to(t_step) on each lockstep tick, then read state,
    specific_force_body() and pop_contact_events().

    Contact: touchdown is checked at every internal step against the latest deck state (linearly
    extrapolated from its stamp); before the first set_deck there is no deck and no contact, and a
    vehicle already at or below the gear height when the deck appears touches down at once. On
    touchdown the vehicle is carried by the deck (position offset frozen, velocity = deck velocity,
    attitude keeps tracking R_d) until the net vertical force -T (R e3)_z + m g + Delta_z turns
    upward, which is a lift-off.
    """

    def __init__(
        self,
        params: PlantParams | None = None,
        disturbance: DisturbanceModel | None = None,
        initial_position: Vec3 = _ZERO,
        initial_velocity: Vec3 = _ZERO,
        initial_yaw: float = 0.0,
        t0: float = 0.0,
        *,
        initial_quaternion: Quat | None = None,
        initial_omega: Vec3 = _ZERO,
        on_contact: Callable[[ContactEvent], None] | None = None,
    ) -> None:
        """initial_quaternion, when given, overrides initial_yaw for the attitude (and the hold yaw
        is taken from it). on_contact is called with each ContactEvent as it happens."""
        self.params = p = params or PlantParams()
        self._disturbance = disturbance
        self._const_dist: Vec3 | None = None
        if disturbance is None:
            self._const_dist = _ZERO
        elif disturbance.is_constant:
            self._const_dist = disturbance.at(t0)
        self._model_const = self._const_dist  # the model's constant Delta, without the external force
        self._external: Vec3 | None = None  # None = zero: no addition, so outputs stay bit-identical
        self._h = 1.0 / p.step_hz
        self._step = _rigid_step(p) if p.model == "rigid" else _translational_step(p)
        self._t = float(t0)
        if initial_quaternion is None:
            q = (0.0, 0.0, math.sin(0.5 * initial_yaw), math.cos(0.5 * initial_yaw))
        else:
            n = math.sqrt(sum(c * c for c in initial_quaternion))
            qx, qy, qz, qw = (c / n for c in initial_quaternion)
            q = (qx, qy, qz, qw)
            r = quaternion_to_rotation(q)
            initial_yaw = math.atan2(r[1][0], r[0][0])
        self._s: _State = (*initial_position, *initial_velocity, *q, *initial_omega)
        hold = (0.0, 0.0, p.mass * p.gravity) if p.hold_until_first_command else _ZERO
        self._apply(applied_command(hold, initial_yaw, p))  # translational: attitude := R_d
        self._has_command = False
        self._deck: DeckTrack | None = None
        self._in_contact = False
        self._offset = (0.0, 0.0)
        self.contact_events: list[ContactEvent] = []
        self._unread = 0
        self._on_contact = on_contact

    # ---- inputs -------------------------------------------------------------------------------

    def set_command(self, u: Vec3, yaw: float, t: float | None = None) -> AppliedCommand:
        """Apply thrust vector u (N, world NED, eq 5) and yaw (rad) from time t on.

        The plant first integrates up to t with the previous command. A t at or before the current
        time (or None) applies the command now: the plant cannot rewind. Returns the command after
        the tilt and thrust limits (see limit_thrust_vector).
        """
        if t is not None and t > self._t:
            self.advance_to(t)
        self._has_command = True
        return self._apply(applied_command(u, yaw, self.params))

    def set_external_force(self, fx: float, fy: float, fz: float, t: float | None = None) -> None:
        """Add (fx, fy, fz) (N, world NED; a wind gust) to Delta from the next integration step on.

        Like set_command, the plant first integrates up to t (a t at or before now: from now). The
        force is held until the next call; (0, 0, 0) removes it.
        """
        if t is not None and t > self._t:
            self.advance_to(t)
        f = (float(fx), float(fy), float(fz))
        self._external = None if f == _ZERO else f
        base = self._model_const
        if base is not None:
            self._const_dist = base if self._external is None else (base[0] + f[0], base[1] + f[1], base[2] + f[2])

    @property
    def external_force(self) -> Vec3:
        """The force set_external_force added to Delta (N, world NED)."""
        return self._external if self._external is not None else _ZERO

    def set_deck(
        self, t: float, z: float, vz: float, x: float = 0.0, y: float = 0.0, vx: float = 0.0, vy: float = 0.0
    ) -> None:
        """Latest deck state (world NED, stamped t); the plant extrapolates it linearly in time."""
        self._deck = DeckTrack(t, z, vz, x, y, vx, vy)

    def advance_to(self, t: float) -> PlantState:
        """Integrate from the current time to t and return the state at t.

        Fixed steps of 1/step_hz; the last step is shortened to end exactly on t (a remainder
        within 1e-6 of a step is merged into the previous step rather than taken on its own).
        t earlier than the current time raises ValueError.
        """
        if t < self._t - 1e-9 * self._h:
            raise ValueError(f"cannot integrate backwards: now {self._t!r}, asked {t!r}")
        h = self._h
        while True:
            remaining = t - self._t
            if remaining <= 1e-9 * h:
                break
            self._step_once(remaining if remaining < h * (1.0 + 1e-6) else h)
        self._t = t
        return self.state

    # ---- outputs ------------------------------------------------------------------------------

    @property
    def time(self) -> float:
        return self._t

    @property
    def state(self) -> PlantState:
        s = self._s
        return PlantState(self._t, s[0:3], s[3:6], s[6:10], s[10:13])

    @property
    def command(self) -> AppliedCommand:
        """The command in force (the hold or zero command until the first set_command)."""
        return self._command

    @property
    def has_command(self) -> bool:
        return self._has_command

    @property
    def in_contact(self) -> bool:
        return self._in_contact

    def specific_force_body(self) -> Vec3:
        """What an ideal accelerometer reads now: R^T (a - g e3), body FRD (m/s^2).

        In flight that is R^T (-T R e3 + Delta) / m, i.e. (0, 0, -g) hovering level. On the deck
        it is R^T (-g e3): the deck acceleration is not known to the plant (linear extrapolation).
        """
        s = self._s
        r = quaternion_to_rotation(s[6:10])
        if self._in_contact:
            fx, fy, fz = 0.0, 0.0, -self.params.gravity
        else:
            dx, dy, dz = self._disturbance_at(self._t)
            thrust, inv_m = self._command.thrust, 1.0 / self.params.mass
            fx = (dx - thrust * r[0][2]) * inv_m
            fy = (dy - thrust * r[1][2]) * inv_m
            fz = (dz - thrust * r[2][2]) * inv_m
        return (
            r[0][0] * fx + r[1][0] * fy + r[2][0] * fz,
            r[0][1] * fx + r[1][1] * fy + r[2][1] * fz,
            r[0][2] * fx + r[1][2] * fy + r[2][2] * fz,
        )

    def pop_contact_events(self) -> list[ContactEvent]:
        """Events recorded since the previous call (contact_events keeps them all)."""
        new = self.contact_events[self._unread :]
        self._unread = len(self.contact_events)
        return new

    # ---- internals ----------------------------------------------------------------------------

    def _apply(self, cmd: AppliedCommand) -> AppliedCommand:
        self._command = cmd
        if self.params.model == "rigid":
            r = quaternion_to_rotation(cmd.attitude)
            self._packed: tuple[float, ...] = (cmd.thrust, *r[0], *r[1], *r[2])
        else:
            self._packed = (*cmd.u, *cmd.attitude)
            self._s = (*self._s[:6], *cmd.attitude, 0.0, 0.0, 0.0)
        return cmd

    def _disturbance_at(self, t: float) -> Vec3:
        if self._const_dist is not None:
            return self._const_dist
        d = self._disturbance.at(t)  # type: ignore[union-attr]  # (set whenever _const_dist is None)
        e = self._external
        if e is None:
            return d
        return (d[0] + e[0], d[1] + e[1], d[2] + e[2])

    def _step_once(self, dt: float) -> None:
        t0 = self._t
        t1 = t0 + dt
        d0 = self._disturbance_at(t0)
        dh = self._disturbance_at(t0 + 0.5 * dt)
        d1 = self._disturbance_at(t1)
        if self._in_contact and self._net_force_up(d0):
            self._in_contact = False
            self._record(LIFTOFF, t0, self._s, _ZERO)
        s1 = self._step(self._s, dt, self._packed, d0, dh, d1)
        deck = self._deck
        if self._in_contact:
            s1 = self._carried(s1, t1)
        elif deck is not None and s1[2] - deck.z_at(t1) + self.params.gear_height >= 0.0:
            s1 = self._touchdown(s1, t0, dt, d0)
        self._s = s1
        self._t = t1

    def _net_force_up(self, dist: Vec3) -> bool:
        p = self.params
        qx, qy = self._s[6], self._s[7]
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        return -self._command.thrust * r22 + p.mass * p.gravity + dist[2] < 0.0

    def _touchdown(self, s1: _State, t0: float, dt: float, d0: Vec3) -> _State:
        deck = self._deck
        assert deck is not None
        s0, gear = self._s, self.params.gear_height
        gap0 = s0[2] - deck.z_at(t0) + gear
        gap1 = s1[2] - deck.z_at(t0 + dt) + gear
        frac = first_crossing(gap0, dt * (s0[5] - deck.vz), gap1, dt * (s1[5] - deck.vz))
        tc = t0 + frac * dt
        sc = s0
        if frac > 0.0:
            # Re-integrate the part of the step up to the crossing for the state at touchdown.
            dtc = frac * dt
            sc = self._step(s0, dtc, self._packed, d0, self._disturbance_at(t0 + 0.5 * dtc),
                            self._disturbance_at(tc))  # fmt: skip
        xd, yd, zd = deck.position_at(tc)
        self._offset = (sc[0] - xd, sc[1] - yd)
        self._in_contact = True
        touch = (sc[0], sc[1], zd - gear, *sc[3:])
        self._record(TOUCHDOWN, tc, touch, (sc[3] - deck.vx, sc[4] - deck.vy, sc[5] - deck.vz))
        # The rotation does not depend on the translation: keep s1's, carry the rest of the step.
        return self._carried(s1, t0 + dt)

    def _carried(self, s: _State, t: float) -> _State:
        deck = self._deck
        assert deck is not None
        xd, yd, zd = deck.position_at(t)
        return (xd + self._offset[0], yd + self._offset[1], zd - self.params.gear_height,
                deck.vx, deck.vy, deck.vz, *s[6:])  # fmt: skip

    def _record(self, kind: str, t: float, s: _State, rel: Vec3) -> None:
        deck = self._deck
        assert deck is not None
        event = ContactEvent(kind, t, deck.z_at(t) - s[2], rel, (s[0], s[1], s[2]))  # type: ignore[arg-type]  # (rel is a 3-tuple of floats built from the state)
        self.contact_events.append(event)
        if self._on_contact is not None:
            self._on_contact(event)
