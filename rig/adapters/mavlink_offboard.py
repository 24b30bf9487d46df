"""PX4 offboard rules for the MAVLink bridge, as a state machine without I/O.

PX4 accepts offboard only after it has received set-points at more than 2 Hz for over a second, and
leaves offboard (failsafe) when they stop; it is the pilot's mode switch or PX4's failsafe that takes
the vehicle back. The bridge therefore:

- waiting:  no autopilot HEARTBEAT yet (or lost while priming): sends no set-point.
- priming:  autopilot heard: forwards every fresh controller command (the > 2 Hz stream PX4 needs
            before the switch). With mavlink.arm / mavlink.request_offboard it arms and asks for
            offboard once the stream has lasted mavlink.offboard_prime seconds, retrying each second.
- offboard: the autopilot reports offboard: forwards every fresh command.
- stopped:  latched after a disarm (armed -> disarmed), a mode change away from offboard, or no
            autopilot HEARTBEAT for mavlink.heartbeat_timeout seconds while in offboard: sends
            nothing, never re-arms or re-requests offboard, until the operator re-engages
            (`engage`, via the bridge's parameter queryable).

A command older than mavlink.setpoint_timeout is never forwarded, so a stalled controller stops the
stream and PX4's own offboard-loss failsafe (COM_OF_LOSS_T) takes over. Set-points are never resent
by the bridge: the stream is the controller's proof of life.
"""

from __future__ import annotations

from dataclasses import dataclass, field

WAITING, PRIMING, OFFBOARD, STOPPED = "waiting", "priming", "offboard", "stopped"
MAX_GAP_S = 0.5  # a pause longer than this restarts the priming clock (PX4 needs > 2 Hz)


@dataclass(frozen=True)
class OffboardConfig:
    heartbeat_timeout: float = 1.5
    setpoint_timeout: float = 0.5
    prime_s: float = 1.5
    request_offboard: bool = False
    arm: bool = False
    retry_s: float = 1.0

    @classmethod
    def from_config(cls, mc: dict) -> OffboardConfig:
        return cls(heartbeat_timeout=mc["heartbeat_timeout"], setpoint_timeout=mc["setpoint_timeout"],
                   prime_s=mc["offboard_prime"], request_offboard=mc["request_offboard"], arm=mc["arm"])


@dataclass
class Offboard:
    cfg: OffboardConfig = field(default_factory=OffboardConfig)
    state: str = WAITING
    reason: str = "no autopilot heartbeat yet"
    armed: bool = False
    offboard: bool = False
    mode: str = ""
    last_heartbeat: float | None = None
    stream_since: float | None = None
    last_sent: float | None = None
    last_request: float = -1e18
    sent: int = 0
    events: list[tuple[str, str, int]] = field(default_factory=list)  # (code, text, level) for rig/events

    # ------------------------------------------------------------ inputs
    def heartbeat(self, t: float, armed: bool, offboard: bool, mode: str) -> None:
        was_armed, was_offboard = self.armed, self.offboard
        self.armed, self.offboard, self.mode, self.last_heartbeat = armed, offboard, mode, t
        if self.state == WAITING:
            self._to(PRIMING, f"autopilot heard (mode {mode}, {'armed' if armed else 'disarmed'})", 20)
        if self.state in (PRIMING, OFFBOARD) and was_armed and not armed:
            self._to(STOPPED, "vehicle disarmed", 30)
        elif self.state == OFFBOARD and was_offboard and not offboard:
            self._to(STOPPED, f"autopilot left offboard (mode {mode})", 30)
        elif self.state == PRIMING and offboard and armed:
            self._to(OFFBOARD, "autopilot in offboard: the rig's controller flies the vehicle", 20)

    def tick(self, t: float) -> list[str]:
        """Time-driven rules; returns the requests to send to the autopilot ("arm", "offboard")."""
        if self.last_heartbeat is not None and t - self.last_heartbeat > self.cfg.heartbeat_timeout:
            if self.state == OFFBOARD:
                self._to(STOPPED, f"autopilot heartbeat lost for {t - self.last_heartbeat:.1f} s", 30)
            elif self.state == PRIMING:
                self._to(WAITING, f"autopilot heartbeat lost for {t - self.last_heartbeat:.1f} s", 30)
        if self.last_sent is not None and t - self.last_sent > MAX_GAP_S:
            self.stream_since = None
        if self.state != PRIMING or self.stream_since is None or t - self.stream_since < self.cfg.prime_s:
            return []
        if t - self.last_request < self.cfg.retry_s:
            return []
        if self.cfg.arm and not self.armed:
            self.last_request = t
            return ["arm"]
        if self.cfg.request_offboard and self.armed and not self.offboard:
            self.last_request = t
            return ["offboard"]
        return []

    def may_send(self, t: float, setpoint_t: float) -> bool:
        return self.state in (PRIMING, OFFBOARD) and t - setpoint_t <= self.cfg.setpoint_timeout

    def mark_sent(self, t: float) -> None:
        if self.stream_since is None or (self.last_sent is not None and t - self.last_sent > MAX_GAP_S):
            self.stream_since = t
        self.last_sent = t
        self.sent += 1

    def engage(self, t: float) -> tuple[bool, str]:
        """Operator: leave `stopped` (the vehicle's current arming state becomes the reference)."""
        if self.state != STOPPED:
            return False, f"not stopped (state {self.state})"
        fresh = self.last_heartbeat is not None and t - self.last_heartbeat <= self.cfg.heartbeat_timeout
        self.stream_since = None
        self._to(PRIMING if fresh else WAITING, "re-engaged by the operator", 20)
        return True, f"re-engaged: {self.state}"

    # ------------------------------------------------------------ internals
    def _to(self, state: str, reason: str, level: int) -> None:
        if state == self.state and reason == self.reason:
            return
        self.state, self.reason = state, reason
        if state in (WAITING, STOPPED):
            self.stream_since = None
        self.events.append((f"mavlink.{state}", reason, level))

    def pop_events(self) -> list[tuple[str, str, int]]:
        out, self.events = self.events, []
        return out
