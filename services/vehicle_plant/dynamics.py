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
from typing import NamedTuple

from protocol.frames import quaternion_to_rotation
from services.vehicle_plant.contact import LIFTOFF, TOUCHDOWN, ContactEvent, DeckTrack, first_crossing
from services.vehicle_plant.disturbance import DisturbanceModel
from services.vehicle_plant.params import AppliedCommand, PlantParams, Quat, Vec3, applied_command
from services.vehicle_plant.rk4 import State, rigid_step, translational_step

_ZERO: Vec3 = (0.0, 0.0, 0.0)


class PlantState(NamedTuple):
    time: float  # s
    position: Vec3  # xi, m, world NED
    velocity: Vec3  # v, m/s, world NED
    quaternion: Quat  # R, body FRD -> world NED, (x, y, z, w)
    omega: Vec3  # Omega, rad/s, body FRD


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
        self._step = rigid_step(p) if p.model == "rigid" else translational_step(p)
        self._t = float(t0)
        if initial_quaternion is None:
            q = (0.0, 0.0, math.sin(0.5 * initial_yaw), math.cos(0.5 * initial_yaw))
        else:
            n = math.sqrt(sum(c * c for c in initial_quaternion))
            qx, qy, qz, qw = (c / n for c in initial_quaternion)
            q = (qx, qy, qz, qw)
            r = quaternion_to_rotation(q)
            initial_yaw = math.atan2(r[1][0], r[0][0])
        self._s: State = (*initial_position, *initial_velocity, *q, *initial_omega)
        hold = (0.0, 0.0, p.mass * p.gravity) if p.hold_until_first_command else _ZERO
        self._apply(applied_command(hold, initial_yaw, p))  # translational: attitude := R_d
        self._has_command = False
        self._deck: DeckTrack | None = None
        self._in_contact = False
        self._offset = (0.0, 0.0)
        self._impact: Vec3 = _ZERO  # (m/s, world) velocity change of touchdowns not yet sampled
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

    def sampled_specific_force(self, interval: float) -> Vec3:
        """What an accelerometer sampled every `interval` s reads now (body FRD, m/s^2): the specific
        force plus, the first time after a touchdown, the touchdown's velocity change as its mean over
        the interval. The deck stops the vehicle within one step, between two samples, and a real
        IMU's filtered and integrated output carries that impact; a point sample would miss it, and a
        velocity estimate integrating the IMU would go on descending through the deck."""
        sf = self.specific_force_body()
        dv = self._impact
        if dv == _ZERO or not interval > 0.0:
            return sf
        self._impact = _ZERO
        r = quaternion_to_rotation(self._s[6:10])
        k = 1.0 / interval
        return (sf[0] + k * (r[0][0] * dv[0] + r[1][0] * dv[1] + r[2][0] * dv[2]),
                sf[1] + k * (r[0][1] * dv[0] + r[1][1] * dv[1] + r[2][1] * dv[2]),
                sf[2] + k * (r[0][2] * dv[0] + r[1][2] * dv[1] + r[2][2] * dv[2]))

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

    def _touchdown(self, s1: State, t0: float, dt: float, d0: Vec3) -> State:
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
        rel = (sc[3] - deck.vx, sc[4] - deck.vy, sc[5] - deck.vz)
        im = self._impact
        self._impact = (im[0] - rel[0], im[1] - rel[1], im[2] - rel[2])  # the deck takes the vehicle's v
        self._record(TOUCHDOWN, tc, touch, rel)
        # The rotation does not depend on the translation: keep s1's, carry the rest of the step.
        return self._carried(s1, t0 + dt)

    def _carried(self, s: State, t: float) -> State:
        deck = self._deck
        assert deck is not None
        xd, yd, zd = deck.position_at(t)
        return (xd + self._offset[0], yd + self._offset[1], zd - self.params.gear_height,
                deck.vx, deck.vy, deck.vz, *s[6:])  # fmt: skip

    def _record(self, kind: str, t: float, s: State, rel: Vec3) -> None:
        deck = self._deck
        assert deck is not None
        event = ContactEvent(kind, t, deck.z_at(t) - s[2], rel, (s[0], s[1], s[2]))  # type: ignore[arg-type]  # (rel is a 3-tuple of floats built from the state)
        self.contact_events.append(event)
        if self._on_contact is not None:
            self._on_contact(event)
