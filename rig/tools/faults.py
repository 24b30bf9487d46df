"""Fault injection against a running rig (tests/test_faults.py, bench/faults.py): kill or freeze a
service process and time what the rig does, from the outside (liveliness tokens, the controller's
status) and from the recording (the supervisor's service.* events, the phases, the plant's
command timeout)."""

from __future__ import annotations

import functools
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_ns
from protocol.topics import ALIVE, CAMERA_IMAGE, CONTROLLER_STATUS, DECK_ODOM, EVENTS, FLOW, VEHICLE_ODOM
from rig.runtime import clock, wire
from rig.runtime.ros2_graph import zenoh_key
from rig.tools.discovery import query_service


class TokenWatch:
    """Liveliness tokens rig/alive/<service> (or `key`: rig/standby/* for the standbys) as they come and
    go (monotonic times)."""

    def __init__(self, session: Any, key: str = ALIVE + "*") -> None:
        import zenoh

        self._delete = zenoh.SampleKind.DELETE
        self.log: list[tuple[float, str, bool]] = []  # (time, service, present)
        self._cv = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(key, self._on, history=True)

    def wait_present(self, name: str, timeout: float) -> bool:
        """Until `name`'s token is there now (its latest change put it)."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                last = [p for _t, n, p in self.log if n == name]
                if last and last[-1]:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.1))

    def _on(self, sample: Any) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._cv:
            self.log.append((time.monotonic(), name, sample.kind != self._delete))
            self._cv.notify_all()

    def wait(self, name: str, present: bool, after: float, timeout: float) -> float | None:
        """The first time after `after` that `name`'s token appeared (present) or vanished."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for t, n, p in self.log:
                    if n == name and p == present and t >= after:
                        return t
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(min(left, 0.1))

    def close(self) -> None:
        self._sub.undeclare()


# The controller's flow problems (services/controller/phases.py flow_problem), as its status alarm starts.
FLOW_ALARMS = ("no flow received", "flow stale", "flow status failed", "flow quality", "flow too old")


class PhaseWatch:
    """The controller's phase from its status stream (its own messages, by the wire header)."""

    def __init__(self, session: Any) -> None:
        self.log: list[tuple[float, str]] = []
        self.failsafe_alarms: list[tuple[float, str]] = []  # (time, alarm) of each failsafe status
        self._cv = threading.Condition()
        self._sub = session.declare_subscriber(zenoh_key(CONTROLLER_STATUS), self._on)

    def _on(self, sample: Any) -> None:
        att = sample.attachment
        meta = wire.unpack(att.to_bytes() if att is not None else None, CONTROLLER_STATUS)
        if meta is None or meta.src != "controller":
            return
        try:
            st = codec.decode(m.ControllerStatus, sample.payload.to_bytes())
        except codec.DecodeError:
            return
        with self._cv:
            now = time.monotonic()
            self.log.append((now, st.phase))
            if st.phase == "failsafe":
                self.failsafe_alarms.append((now, st.alarm))
            self._cv.notify_all()

    def wait(self, phases: set[str], after: float, timeout: float) -> float | None:
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for t, p in self.log:
                    if t >= after and p in phases:
                        return t
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cv.wait(min(left, 0.1))

    def since(self, after: float) -> list[str]:
        with self._cv:
            return [p for t, p in self.log if t >= after]

    def alarms(self, after: float) -> set[str]:
        """The kinds of flow problem in the failsafe statuses since `after` (FLOW_ALARMS: "flow stale:
        no sample for 0.36 s ..." is "flow stale")."""
        with self._cv:
            parts = [x for t, a in self.failsafe_alarms if t >= after for x in a.split("; ")]
        return {k for x in parts for k in FLOW_ALARMS if x.startswith(k)}

    def entries(self, after: float) -> list[tuple[float, str]]:
        with self._cv:
            return [(t, p) for t, p in self.log if t >= after]

    def close(self) -> None:
        self._sub.undeclare()


@dataclass
class Fault:
    service: str
    signal: str
    old_pid: int
    new_pid: int | None = None
    t_fault: float = 0.0
    wall_ns: int = 0  # Unix time of the fault (the stamps of the recording)
    token_gone_s: float | None = None  # fault -> liveliness token gone
    token_back_s: float | None = None  # fault -> token of the restarted service
    phases: list[str] = field(default_factory=list)  # distinct controller phases after the fault
    alarms: list[str] = field(default_factory=list)  # kinds of flow problem in failsafe after the fault
    recovered_s: float | None = None  # fault -> controller back in the expected phase

    def as_dict(self) -> dict[str, Any]:
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def inject(pids: Callable[[], dict[str, int]], tokens: TokenWatch, phases: PhaseWatch | None, service: str,
           sig: int = signal.SIGKILL, back_timeout: float = 20.0, recover: set[str] | None = None,
           recover_timeout: float = 20.0, settle: float = 1.0) -> Fault:
    """Send `sig` to `service`, then wait for its token to go and come back (a restart by the
    supervisor) and, with `recover`, for the controller to report one of those phases again after
    having watched the flight for `settle` s past the restart (a failsafe takes a few periods)."""
    old = pids()[service]
    f = Fault(service, signal.Signals(sig).name, old)
    f.t_fault = time.monotonic()
    f.wall_ns = clock.now_ns()
    os.kill(old, sig)
    gone = tokens.wait(service, False, f.t_fault, back_timeout)
    if gone is not None:
        f.token_gone_s = gone - f.t_fault
        back = tokens.wait(service, True, gone, back_timeout)
        if back is not None:
            f.token_back_s = back - f.t_fault
    deadline = time.monotonic() + back_timeout
    while time.monotonic() < deadline:
        new = pids().get(service)
        if new is not None and new != old:
            f.new_pid = new
            break
        time.sleep(0.05)  # polling processes.json, rewritten by the supervisor at each spawn
    if phases is not None and recover:
        t_back = f.t_fault + (f.token_back_s or 0.0)
        time.sleep(max(0.0, t_back + settle - time.monotonic()))  # watch the flight after the restart
        if phases.wait(recover, t_back + settle, recover_timeout) is not None:
            # back in `recover` since the first status after the last one outside it
            log = phases.entries(f.t_fault)
            last_out = max((i for i, (_t, p) in enumerate(log) if p not in recover), default=-1)
            if last_out < 0:
                f.recovered_s = 0.0  # the flight never left `recover`
            elif last_out + 1 < len(log):
                f.recovered_s = log[last_out + 1][0] - f.t_fault
        seen: list[str] = []
        for p in phases.since(f.t_fault):
            if not seen or seen[-1] != p:
                seen.append(p)
        f.phases = seen
        f.alarms = sorted(phases.alarms(f.t_fault))
    return f


# ------------------------------------------------------------------ from the recording
def recorded_events(mcap: Path | list[Path]) -> list[Any]:
    from rig.record.analysis import messages

    paths = mcap if isinstance(mcap, list) else [mcap]
    out = [e for p in paths for e in messages(p, EVENTS)]
    return sorted(out, key=lambda e: to_ns(e.header.stamp))


def event_data(ev: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in ev.data}


def recorded_phases(mcap: Path | list[Path]) -> list[tuple[float, str, str]]:
    """(stamp s, phase, alarm) at each change of the controller's phase."""
    from rig.record.analysis import messages

    paths = mcap if isinstance(mcap, list) else [mcap]
    status = sorted((s for p in paths for s in messages(p, CONTROLLER_STATUS)),
                    key=lambda s: to_ns(s.header.stamp))
    out: list[tuple[float, str, str]] = []
    for s in status:
        if not out or out[-1][1] != s.phase:
            out.append((to_ns(s.header.stamp) / 1e9, s.phase, s.alarm))
    return out


# ------------------------------------------------------------------ restart times
# The stream that says a service is back in the recording (the ground station publishes none at a
# steady rate; the recorder's is its new file).
RESTART_TOPIC = {"moving-deck": DECK_ODOM, "vehicle-plant": VEHICLE_ODOM,
                 "camera-renderer": CAMERA_IMAGE, "flow-estimator": FLOW,
                 "controller": CONTROLLER_STATUS, "recorder": None, "ground-station": None}


def recorded_back_s(files: list[Path], service: str, kill_ns: int) -> float | None:
    """Kill -> the first message of the restarted `service` in the recording (s): its RESTART_TOPIC
    published after the kill, or for the recorder the first message of the file it started after it."""
    import bisect

    if service == "recorder":
        after = [t for t in (_first_ns(f) for f in files if f.name != "rig.mcap") if t is not None and t > kill_ns]
        return (min(after) - kill_ns) / 1e9 if after else None
    topic = RESTART_TOPIC.get(service)
    if topic is None:
        return None
    times = _topic_ns(tuple(files), topic)
    i = bisect.bisect_right(times, kill_ns)
    return (times[i] - kill_ns) / 1e9 if i < len(times) else None


@functools.lru_cache(maxsize=64)
def _first_ns(path: Path) -> int | None:
    from rig.record.analysis import records

    return min((r.log_ns for r in records(path)), default=None)


@functools.lru_cache(maxsize=64)
def _topic_ns(files: tuple[Path, ...], topic: str) -> list[int]:
    from rig.record.analysis import records

    return sorted(r.log_ns for f in files for r in records(f, [topic]))


def kill_for_restart(pids: Callable[[], dict[str, int]], session: Any, tokens: TokenWatch,
                     standbys: TokenWatch | None, service: str, standby_timeout: float = 60.0,
                     back_timeout: float = 30.0) -> dict[str, Any]:
    """kill -9 of `service` (once its standby is ready, with `standbys`), then: its new process (from
    processes.json), the first answer of that process on rig/param/<service> (its "process" pid; the
    queryable is declared just before the liveliness token), and the liveliness token back. A restart
    faster than Zenoh's detection of the dead session can leave the token without a gap (the router
    still had it from the dead process): then `token_back_s` is None and `answer_s` still says."""

    ready = standbys.wait_present(service, standby_timeout) if standbys is not None else False
    for _ in range(50):
        old = pids()[service]
        t0, wall = time.monotonic(), clock.now_ns()
        try:
            os.kill(old, signal.SIGKILL)
            break
        except ProcessLookupError:  # processes.json names a process that just ended (being replaced)
            time.sleep(0.1)
    else:
        raise RuntimeError(f"{service}: processes.json keeps naming a process that does not exist ({old})")
    row: dict[str, Any] = {"service": service, "standby_ready": ready, "wall_ns": wall, "new_pid": None,
                           "answer_s": None, "token_gone_s": None, "token_back_s": None}
    deadline = t0 + back_timeout
    new = None
    while time.monotonic() < deadline:
        new = pids().get(service)
        if new is not None and new != old:
            row["new_pid"] = new
            break
        time.sleep(0.005)  # polling processes.json, rewritten by the supervisor at each spawn
    while new is not None and new != old and time.monotonic() < deadline:
        answer = query_service(session, service, timeout=1.0)
        if answer is not None and answer.get("process", {}).get("pid") == new:
            row["answer_s"] = time.monotonic() - t0
        if row["answer_s"] is not None:
            break
        time.sleep(0.005)  # asking again: the new process declares its queryable once set up
    gone = tokens.wait(service, False, t0, 0.0)
    if gone is not None:
        row["token_gone_s"] = gone - t0
        back = tokens.wait(service, True, gone, 2.0)
        row["token_back_s"] = back - t0 if back is not None else None
    return row


def wait_publishing(session: Any, service: str, after_ns: int, timeout: float) -> bool:
    """Until `service` publishes its RESTART_TOPIC again, a message stamped (wire header) after `after_ns`
    (Unix ns): a restarted service is running again, not only up. True at once for a service without one."""
    topic = RESTART_TOPIC.get(service)
    if topic is None:
        return True
    seen = threading.Event()

    def on(sample: Any) -> None:
        att = sample.attachment
        meta = wire.unpack(att.to_bytes() if att is not None else None, topic)
        if meta is not None and meta.src == service and meta.pub_ns > after_ns:
            seen.set()

    sub = session.declare_subscriber(zenoh_key(topic), on)
    try:
        return seen.wait(timeout)
    finally:
        sub.undeclare()
