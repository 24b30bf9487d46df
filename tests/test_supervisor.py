"""The supervisor with real processes in real time: restarts, Ctrl-C, recorder SIGKILL."""

from __future__ import annotations

import os
import shutil
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh
from mcap.reader import make_reader

from protocol.topics import CONTROLLER_STATUS
from rig.record.analysis import messages, records
from rig.record.mcap_tools import recover
from rig.runtime.ros2_graph import zenoh_key
from tests.conftest import RigProcess, pid_alive, run_rig, summary

HOVER = ["--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "60"]



def test_kill9_of_a_service_is_detected_and_restarted_and_publishes_again(tmp_path: Path) -> None:
    """The behaviour; the time it takes (1 s, median of 5 per service) is in tests/test_faults.py and
    bench/restart.py, whose figures depend on the machine."""
    from rig.runtime import wire

    rig = RigProcess(tmp_path / "run", *HOVER)
    try:
        rig.wait_ready()
        back = threading.Event()
        gone = threading.Event()
        publishing = threading.Event()
        times: dict[str, float] = {}

        def on_token(sample) -> None:
            if not str(sample.key_expr).endswith("/controller"):
                return
            if sample.kind == zenoh.SampleKind.DELETE:
                times["gone"] = time.monotonic()
                gone.set()
            elif gone.is_set():
                times["back"] = time.monotonic()
                back.set()

        seqs: list[int] = []
        before = threading.Event()
        n_before = [0]

        def on_status(sample) -> None:
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            meta = wire.unpack(att, CONTROLLER_STATUS)
            if meta is None or meta.src != "controller":
                return
            # the new process counts its messages from 1 again
            if back.is_set() and meta.seq <= n_before[0] and "publishing" not in times:
                times["publishing"] = time.monotonic()
                publishing.set()
            seqs.append(meta.seq)
            before.set()

        sub = rig.session().liveliness().declare_subscriber("rig/alive/*", on_token)
        status = rig.session().declare_subscriber(zenoh_key(CONTROLLER_STATUS), on_status)
        # The supervisor keeps a standby per service, started once the rig is up: the restart promotes it.
        deadline = time.monotonic() + 90.0
        while "controller" not in rig.standby_pids() and time.monotonic() < deadline:
            time.sleep(0.1)  # polling processes.json, rewritten by the supervisor at each spawn
        assert rig.standby_pids().get("controller") is not None, "no standby of the controller"
        rig.wait_alive([], 60.0, key="rig/standby/controller")
        assert before.wait(10.0), "no controller status before the kill"
        # The standby to be promoted: the current one (a standby that died at its start was replaced, and
        # a killed process's token outlives it for a lease: standby.died in the events says so).
        standby = rig.standby_pids().get("controller")
        assert standby is not None and pid_alive(standby), rig.standby_pids()
        n_before[0] = max(seqs)
        old = rig.pids()["controller"]
        t_kill = time.monotonic()
        os.kill(old, signal.SIGKILL)
        # Bounds for a machine 3x slower than the development one and busy: behaviour, not speed.
        assert gone.wait(10.0), "the killed controller's token never went"
        assert back.wait(20.0), "controller never came back"
        assert publishing.wait(10.0), "the restarted controller publishes no status"
        print(f"kill -9 controller: token gone after {times['gone'] - t_kill:.3f} s, back after "
              f"{times['back'] - t_kill:.3f} s, publishing after {times['publishing'] - t_kill:.3f} s")
        new = rig.pids()["controller"]
        assert new == standby and pid_alive(new) and not pid_alive(old)
        sub.undeclare()
        status.undeclare()
    finally:
        out = rig.close()
    assert rig.proc.returncode == 0, out[-3000:]
    all_events = list(messages(tmp_path / "run" / "rig.mcap", "rig/events"))
    print("standby events:", [(e.code, e.text) for e in all_events if e.code.startswith("standby.")])
    events = [e for e in all_events if e.code.startswith("service.")]
    assert [e.code for e in events] == ["service.died", "service.restarted"], events
    assert {kv.key: kv.value for kv in events[1].data}["standby"] == "True"


def test_a_service_frozen_in_its_first_minute_is_killed_and_restarted(tmp_path: Path) -> None:
    """A process whose token came and went is hung, whenever that happens: the supervisor does not wait
    for run.startup_timeout (60 s) to pass since its start, which is longer than a whole landing. The
    victim is the ground station, a sink: the control chain flies on through the freeze."""
    import itertools

    from protocol.stamps import to_ns
    from rig.tools.faults import TokenWatch, event_data, inject, recorded_events

    out = tmp_path / "run"
    rig = RigProcess(out, *HOVER, "--set", "flow.mode=oracle")
    try:
        rig.wait_ready()
        tokens = TokenWatch(rig.session())
        assert tokens.wait_present("ground-station", 30.0)
        t_start = time.monotonic()
        f = inject(rig.pids, tokens, None, "ground-station", signal.SIGSTOP, back_timeout=30.0)
        tokens.close()
        print(f.as_dict())
        # Bounds for a machine 3x slower than the development one and busy: the token goes after one lease
        # (zenoh.lease_ms, 2 s), the kill follows run.liveliness_grace (1 s) later; the old rule waited
        # until 60 s after the start.
        assert f.token_gone_s is not None, f.as_dict()
        assert f.new_pid is not None and f.token_back_s is not None, f.as_dict()
        assert not pid_alive(f.old_pid)
        assert time.monotonic() - t_start < 45.0
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    events = recorded_events(out / "rig.mcap")
    codes = [(e.code, event_data(e).get("service")) for e in events if e.code.startswith("service.")]
    assert codes == [("service.unresponsive", "ground-station"), ("service.died", "ground-station"),
                     ("service.restarted", "ground-station")], codes
    status = sorted(to_ns(s.header.stamp) for s in messages(out / "rig.mcap", CONTROLLER_STATUS))
    t_fault = f.wall_ns
    around = [t for t in status if t_fault - 10**9 <= t <= t_fault + round((f.token_back_s + 1.0) * 1e9)]
    gap = max(b - a for a, b in itertools.pairwise(around)) / 1e9
    print(f"longest gap in the controller's statuses around the freeze: {gap:.3f} s")
    assert gap < 1.0, gap  # 15 Hz: a frozen sink does not hold the chain back
    phases = {s.phase for s in messages(out / "rig.mcap", CONTROLLER_STATUS) if to_ns(s.header.stamp) >= t_fault}
    assert phases == {"hover"}, phases


def test_ctrl_c_leaves_no_process_and_a_finalized_mcap(tmp_path: Path) -> None:
    rig = RigProcess(tmp_path / "run", *HOVER)
    rig.wait_ready()
    pids = list(rig.pids().values())
    t0 = time.monotonic()
    rig.close(signal.SIGINT, timeout=10)
    elapsed = time.monotonic() - t0
    print(f"Ctrl-C: rig exited after {elapsed:.3f} s")
    assert elapsed < 5.0
    assert not [p for p in pids if pid_alive(p)]
    with open(tmp_path / "run" / "rig.mcap", "rb") as f:
        summary_rec = make_reader(f).get_summary()
    assert summary_rec is not None and summary_rec.statistics.message_count > 0


def test_recorder_sigkill_loses_at_most_1s(tmp_path: Path) -> None:
    run = tmp_path / "run"
    rig = RigProcess(run, *HOVER, "--set", 'services.recorder.restart="never"')
    try:
        rig.wait_ready()
        time.sleep(3.0)  # let the rig record for a while: the test is about what a kill loses
        t_kill_ns = time.time_ns()
        os.kill(rig.pids()["recorder"], signal.SIGKILL)
        snapshot = tmp_path / "killed.mcap"
        shutil.copy(run / "rig.mcap", snapshot)
    finally:
        rig.close()
    recovered = tmp_path / "recovered.mcap"
    n = recover(snapshot, recovered)
    assert n > 100
    last = max(r.log_ns for r in records(recovered))
    lost_s = (t_kill_ns - last) / 1e9
    print(f"recorder SIGKILL: {n} messages recovered, last {lost_s:.3f} s before the kill")
    assert lost_s <= 1.0, f"lost {lost_s:.3f} s"


def test_real_time_start_recorder_first_controller_last(tmp_path: Path) -> None:
    """Real time: the supervisor starts the recorder first, the others once its token is up, the
    controller once theirs are. So the recording holds the controller's first messages (seq 1, its
    start in hover) and the flight starts with the rig up. Before, the services started together: a
    recorder slower than the rest missed their first messages (up to 2 s under load), among them the
    controller's start in hover (counted by tests/test_faults.py), and the controller flew while a
    slow service started. (A new Zenoh peer can still lose its very first messages before its routes
    are complete: 2 or 19 deck odometries at times, so only the controller's streams are checked here.)"""
    out = tmp_path / "run"
    proc = run_rig(out, *HOVER[:-2], "--duration", "6", "--set", "flow.mode=oracle", "--without", "ground-station")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    streams = ("rig/controller/status", "rig/control/thrust", "rig/vehicle/odom", "rig/vehicle/imu",
               "rig/deck/odom", "rig/flow")
    first = {t: min(r.seq for r in records(out / "rig.mcap", [t])) for t in streams}
    print("first recorded seq per stream:", first)
    assert first["rig/controller/status"] == 1 and first["rig/control/thrust"] == 1, first
    starts = [e for e in messages(out / "rig.mcap", "rig/events") if e.code == "phase.hover"]
    assert len(starts) == 1 and "idle -> hover" in starts[0].text
    up = {}  # "HH:MM:SS.mmm SERVICE up (realtime)" in each service's log
    for path in (out / "logs").glob("*.log"):
        line = next(x for x in path.read_text().splitlines() if x.endswith(" up (realtime)"))
        up[path.stem] = line.split()[0]
    print("up at:", up)
    assert min(up, key=up.get) == "recorder" and max(up, key=up.get) == "controller"


def test_a_clean_exit_under_on_failure_or_never_ends_the_service_not_the_run(tmp_path: Path) -> None:
    """SIGTERM makes a service exit with code 0. Under on-failure (the default) and never that is not a
    failure: the service is done (service.exited), not restarted, and the run goes on to a clean end."""
    from protocol import codec
    from protocol import messages as m
    from rig.tools.faults import PhaseWatch, event_data

    out = tmp_path / "run"
    rig = RigProcess(out, *HOVER, "--set", "flow.mode=oracle", "--set", 'services.moving-deck.restart="never"')
    exited: dict[str, float] = {}
    cv = threading.Condition()

    def on_event(sample) -> None:
        ev = codec.decode(m.Event, sample.payload.to_bytes())
        if ev.code in ("service.exited", "service.failed"):
            with cv:
                exited[event_data(ev)["service"]] = time.monotonic() if ev.code == "service.exited" else -1.0
                cv.notify_all()

    victims = ("ground-station", "moving-deck")  # on-failure (default), never
    try:
        rig.wait_ready()
        sub = rig.session().declare_subscriber(zenoh_key("rig/events"), on_event)
        phases = PhaseWatch(rig.session())
        pids = rig.pids()
        for name in victims:
            os.kill(pids[name], signal.SIGTERM)
        with cv:
            cv.wait_for(lambda: set(victims) <= set(exited) or -1.0 in exited.values(), 20.0)
        assert set(exited) == set(victims) and min(exited.values()) > 0, exited  # -1: service.failed
        # The run goes on: the controller keeps flying, the supervisor keeps the other services.
        assert phases.wait({"hover"}, max(exited.values()), 10.0) is not None
        assert rig.proc.poll() is None
        assert set(rig.pids()) == set(pids) - set(victims)
        phases.close()
        sub.undeclare()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    s = summary(out)
    assert s["run"]["ok"] and s["run"]["stop_reason"] == "interrupted", s["run"]
    events = [e for e in messages(out / "rig.mcap", "rig/events") if e.code.startswith("service.")]
    print("supervisor events:", [(e.code, e.text) for e in events])
    assert sorted((e.code, event_data(e)["service"]) for e in events) == [("service.exited", v) for v in victims]


def test_default_landing_runs_in_real_time(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    # The ground station is left out: on 2 cores the real-time rig needs the CPU for its own loop.
    proc = run_rig(out, "--clock", "realtime", "--duration", "40", "--without", "ground-station")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    s = summary(out)
    assert s["run"]["stop_reason"] == "touchdown"
    # The final approach settles at 0.15 m/s (controller.landing); 0.3 m/s leaves room for the real-time
    # loop's delay, and is well under the hard-landing speed (scenario.safe_touchdown_speed, 0.5 m/s).
    assert s["touchdown"] is not None and 0.0 < s["touchdown"]["vertical_speed"] <= 0.3, s["touchdown"]


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_services_end_when_the_supervisor_is_killed(tmp_path: Path, clock: str) -> None:
    # SIGKILL leaves the supervisor no chance to stop them: each service sees its parent go. Two run
    # behind a wrapper shell that stays their parent and outlives the supervisor (as sudo does):
    # they watch the supervisor's own process (run.supervisor).
    wrapper = '["sh", "-c", "\\"$@\\"; exit $?", "sh"]'
    args = ["--clock", clock, "--set", "scenario.land_at=-1", "--duration", "600", "--set", "flow.mode=oracle",
            "--set", f"services.controller.command={wrapper}", "--set", f"services.recorder.command={wrapper}"]
    rig = RigProcess(tmp_path / "run", *args)
    try:
        rig.wait_ready()
        if clock == "realtime":  # the standbys (started one at a time once the rig is up) end too
            deadline = time.monotonic() + 60.0
            while not rig.standby_pids() and time.monotonic() < deadline:
                time.sleep(0.1)  # polling processes.json, rewritten by the supervisor at each spawn
            assert rig.standby_pids(), "no standby started"
        pids = {**rig.pids(), **{f"{k} (standby)": v for k, v in rig.standby_pids().items()}}
        assert len(pids) >= 6, pids
        t0 = time.monotonic()
        rig.proc.kill()
        rig.proc.wait()
        while any(pid_alive(p) for p in pids.values()) and time.monotonic() - t0 < 15.0:
            time.sleep(0.05)  # polling the processes: nothing to wait on for another process's exit
        left = {name: pid for name, pid in pids.items() if pid_alive(pid)}
        elapsed = time.monotonic() - t0
    finally:
        for pid in rig.pids().values():
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)
        rig.close()
    print(f"{clock}: {len(pids) - len(left)} of {len(pids)} services ended within {elapsed:.2f} s "
          "of the supervisor's kill -9")
    assert not left, f"still running {elapsed:.1f} s after the supervisor died: {left}"


def test_only_a_rig_node_stops_a_real_time_run(tmp_path: Path) -> None:
    """run.stop_requested from a bare Zenoh put or a foreign publisher is ignored and reported once
    each; the same request with a rig node's attachment ends the run."""
    from protocol import codec
    from protocol import messages as m
    from protocol.stamps import to_time
    from protocol.topics import EVENTS
    from rig.runtime import clock, wire

    out = tmp_path / "rt"
    rig = RigProcess(out, "--clock", "realtime", "--set", "flow.mode=oracle", "--set", "scenario.land_at=-1",
                     "--duration", "120", "--without", "ground-station")
    ignored: list[str] = []
    cv = threading.Condition()

    def on_event(sample: zenoh.Sample) -> None:
        ev = codec.decode(m.Event, sample.payload.to_bytes())
        if ev.code == "run.stop_ignored":
            with cv:
                ignored.append(ev.text)
                cv.notify_all()

    def stop_request(text: str) -> bytes:
        return codec.encode(m.Event(header=m.Header(stamp=to_time(clock.now_ns())), source="controller",
                                    level=20, code="run.stop_requested", text=text))

    try:
        rig.wait_alive(["controller", "recorder"])
        session = rig.session()
        session.declare_subscriber(zenoh_key(EVENTS), on_event)
        key = zenoh_key(EVENTS)
        foreign = wire.pack(bytes(range(1, 17)), 1, clock.now_ns())  # a GID that is not the rig's
        with cv:
            # Repeated until answered: the first puts may precede the routes to the supervisor.
            deadline = time.monotonic() + 30
            while len(ignored) < 2 and time.monotonic() < deadline:
                session.put(key, stop_request("bare"))
                session.put(key, stop_request("foreign"), attachment=foreign)
                cv.wait(0.5)
        assert len(ignored) == 2, ignored
        assert rig.proc.poll() is None
        assert any("without the rmw_zenoh attachment" in t for t in ignored)
        assert any("foreign publisher 0102" in t for t in ignored)
        session.put(key, stop_request("operator test"), attachment=wire.attach("operator", EVENTS, 1, clock.now_ns()))
        rig.proc.wait(timeout=60)
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    assert "stop: operator test" in log, log[-2000:]
    codes = [e.code for e in messages(out / "rig.mcap", "rig/events")]
    assert codes.count("run.stop_ignored") == 2
