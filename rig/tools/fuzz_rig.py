"""The rig under fuzz: a campaign (rig/tools/fuzz_campaign.py) on a flying rig, and the report of whether it
survived (its processes, liveliness tokens, callbacks and the controller's status stream)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.topics import ALIVE, CONTROLLER_STATUS, EVENTS
from rig.runtime import wire
from rig.runtime.ros2_graph import rig_key, zenoh_key
from rig.runtime.validation import Limits
from rig.tools.discovery import query_params
from rig.tools.fuzz_campaign import run_campaign


class FlightWatch:
    """What the rig does while it is fuzzed: the controller's status (its own, by the wire header),
    and the supervisor's service.* events."""

    def __init__(self, session: Any) -> None:
        self.status: list[tuple[float, str]] = []  # (monotonic receipt time, phase)
        self.alarms: list[tuple[float, str]] = []  # (time, alarm) of failsafe statuses
        self.service_events: list[str] = []
        self._lock = threading.Lock()
        self._subs = [session.declare_subscriber(zenoh_key(CONTROLLER_STATUS), self._on_status),
                      session.declare_subscriber(zenoh_key(EVENTS), self._on_event)]

    @staticmethod
    def _src(sample: Any) -> str:
        att = sample.attachment
        meta = wire.unpack(att.to_bytes() if att is not None else None, rig_key(str(sample.key_expr)))
        return meta.src if meta is not None else "?"

    def _on_status(self, sample: Any) -> None:
        if self._src(sample) != "controller":
            return
        try:
            st = codec.decode(m.ControllerStatus, sample.payload.to_bytes())
        except codec.DecodeError:
            return
        with self._lock:
            self.status.append((time.monotonic(), st.phase))
            if st.phase == "failsafe":
                self.alarms.append((time.monotonic(), st.alarm))

    def _on_event(self, sample: Any) -> None:
        if self._src(sample) != "supervisor":
            return
        try:
            ev = codec.decode(m.Event, sample.payload.to_bytes())
        except codec.DecodeError:
            return
        if ev.code.startswith("service."):
            with self._lock:
                self.service_events.append(f"{ev.code}: {ev.text}")

    def wait_phase(self, phase: str, timeout: float) -> bool:
        """Until the controller reports `phase` (polling what its status stream delivered)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if self.status and self.status[-1][1] == phase:
                    return True
            time.sleep(0.05)
        return False

    def window(self, t0: float, t1: float) -> list[str]:
        with self._lock:
            return [p for t, p in self.status if t0 <= t <= t1]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def _process_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, IndexError):
        return False


def fuzz_rig(session: Any, out_dir: Any, lim: Limits, per_topic: int, *, seed: int = 1, rate_hz: float = 1000.0,
             burst: int = 0,
             controller_rate_hz: float = 15.0, phase: str = "hover", tolerate: tuple[str, ...] = (),
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Fuzz a running rig (run folder `out_dir`) and check it survived: the report of one campaign.

    ok means: every prediction matched, no service process died or was replaced, every liveliness
    token is still there, no callback raised, and the controller kept publishing its status at
    >= 80% of its rate, in `phase` throughout, except for failsafe episodes whose alarm starts with
    one of `tolerate` (e.g. "flow status failed": a vision frame whose tracking failed, which a
    long vision hover on a loaded machine shows without any fuzzing; reported, not hidden)."""
    from pathlib import Path

    procs = Path(out_dir) / "processes.json"
    pids_before = json.loads(procs.read_text())["services"]
    watch = FlightWatch(session)
    if not watch.wait_phase(phase, 60.0):
        watch.close()
        return {"ok": False, "problems": [f"the controller never reached {phase}"], "per_topic": []}
    t0 = time.monotonic()
    results = run_campaign(session, lim, per_topic, seed=seed, rate_hz=rate_hz, burst=burst, log=log)
    t1 = time.monotonic()
    pids_after = json.loads(procs.read_text())["services"]
    alive = sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in session.liveliness().get(ALIVE + "*", timeout=2.0)
                   if r.ok is not None)
    params = query_params(session)
    watch.close()
    phases = watch.window(t0, t1)
    errors = {f"{s}/{t}": {r: n for r, n in st.get("rejected", {}).items() if r in ("callback-error", "invalid")}
              for s, info in params.items() for t, st in info.get("stats", {}).items()}
    errors = {k: v for k, v in errors.items() if v}
    problems = [x for r in results for x in r.mismatches()]
    if pids_after != pids_before:
        problems.append(f"service processes changed: {pids_before} -> {pids_after}")
    dead = [n for n, pid in pids_after.items() if not _process_alive(pid)]
    if dead:
        problems.append(f"dead: {dead}")
    missing = sorted(set(pids_after) - set(alive))
    if missing:
        problems.append(f"liveliness tokens missing: {missing}")
    if watch.service_events:
        problems.append(f"supervisor events: {watch.service_events}")
    if errors:
        problems.append(f"callbacks raised: {errors}")
    expected = controller_rate_hz * (t1 - t0)
    if len(phases) < 0.8 * expected:
        problems.append(f"controller status: {len(phases)} in {t1 - t0:.1f} s (expected about {expected:.0f})")
    with watch._lock:
        alarms = [a for t, a in watch.alarms if t0 <= t <= t1]
    tolerated = bool(alarms) and all(a.startswith(tolerate) for a in alarms) if tolerate else False
    other = sorted(set(phases) - {phase} - ({"failsafe"} if tolerated else set()))
    if other:
        problems.append(f"controller phases {other} (expected {phase} throughout)")
    sent = sum(r.sent for r in results)
    deliveries = sum(r.sent * len(r.subscribers) for r in results)
    report = {"ok": not problems, "problems": problems, "payloads": sent, "deliveries": deliveries,
              "topics": len(results), "seconds": round(t1 - t0, 1), "status_messages": len(phases),
              "phases": sorted(set(phases)), "failsafe_alarms": sorted(set(alarms)),
              "failsafe_statuses": len(alarms), "services": sorted(pids_after), "alive": alive,
              "per_topic": [r.as_dict() for r in results]}
    log(f"fuzz: {sent} payloads on {len(results)} topics ({deliveries} deliveries) in {t1 - t0:.1f} s: "
        f"{'OK' if not problems else 'PROBLEMS: ' + '; '.join(problems)}")
    return report
