"""Faults with real processes in real time (issue 8): kill -9 of every service in turn during a hover
and during a landing, SIGKILL of the recorder and recovery of its file, a frozen service caught by
its vanished liveliness token, restart policies and limits, and a 2 s cut of the link between two
network namespaces. Figures over more repetitions: bench/faults.py and docs/reliability.md."""

from __future__ import annotations

import itertools
import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from protocol.stamps import to_ns
from rig.record.analysis import messages, records
from rig.record.mcap_tools import recover
from rig.tools.faults import PhaseWatch, TokenWatch, event_data, inject, recorded_events, recorded_phases
from tests.conftest import RigProcess
from tests.test_multihost import finished, rig_config, rig_up, router, topology  # noqa: F401 (fixtures)

# Real-time fault campaign (about 2 minutes, sensitive to a loaded machine): `make test-faults`.
pytestmark = pytest.mark.faults

HOVER = ["--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "120"]
# The rig resumes hover by itself once the flow is healthy again, so that each fault starts from a hover.
RESUME = ["--set", "controller.failsafe.auto_resume=true"]
# 3 m up (as bench/faults.py): the failsafe descent (0.49 m/s^2) reaches the deck from 2 m after 2.9 s,
# and a camera restart took 3.0 s once on the loaded machine (touchdown: the run ends); from 3 m 3.5 s.
# (Holding the last command instead is no better: in the oscillation after a plant restart it was 5 %
# below hover thrust once.)
HIGH = ["--set", "vehicle.initial_position=[0.0, 0.0, -3.0]"]
ORDER = ("moving-deck", "vehicle-plant", "camera-renderer", "flow-estimator", "controller", "ground-station")


def _died_and_restarted(events: list, service: str) -> tuple[list, list]:
    died = [e for e in events if e.code == "service.died" and event_data(e).get("service") == service]
    back = [e for e in events if e.code == "service.restarted" and event_data(e).get("service") == service]
    return died, back


def _check_command_timeout(mcap: Path, events: list) -> float:
    """The plant holds the last command for vehicle.command_timeout (0.5 s), then levels and descends:
    a plant.command_timeout event exactly when the longest gap in the thrust commands was longer."""
    thrust = sorted(to_ns(t.header.stamp) for t in messages(mcap, "rig/control/thrust"))
    gap_s = max(b - a for a, b in itertools.pairwise(thrust)) / 1e9
    # (the controller is stopped first at the end of a run: the plant's timeout after the last command)
    timeouts = [e for e in events if e.code == "plant.command_timeout" and to_ns(e.header.stamp) < thrust[-1]]
    print(f"longest gap in thrust commands {gap_s:.3f} s, command timeouts {len(timeouts)}")
    # The gap is between the commands' stamps (the controller's ticks); the plant times their arrivals,
    # which a restart shifts by tens of ms (0.533 s of stamps gave no timeout once): clearly longer than
    # the timeout, an event; clearly shorter, none; in between, either.
    if gap_s > 0.5 + 0.05:
        assert timeouts, (gap_s, len(timeouts))
    if gap_s < 0.5 - 0.05:
        assert not timeouts, (gap_s, len(timeouts))
    return gap_s


STALE_S = 5 / 15  # controller.failsafe.stale_periods controller periods


def _flow_gap(mcap: Path, f) -> float:
    """The longest gap in the recorded flow from the last sample before the fault to a few seconds
    after the restart (not an earlier fault's gap)."""
    flow = sorted(to_ns(x.header.stamp) for x in messages(mcap, "rig/flow"))
    around = [max(t for t in flow if t <= f.wall_ns)] + [
        t for t in flow if f.wall_ns < t <= f.wall_ns + (f.token_back_s + 3.0) * 1e9]
    return max(b - a for a, b in itertools.pairwise(around)) / 1e9


def _check_failsafe_matches_the_gap(gap_s: float, phases: list[str]) -> None:
    """Failsafe when the flow stopped for clearly longer than the threshold (plus a controller step and
    the estimator's latency), none when clearly shorter; in between either."""
    if gap_s > STALE_S + 2 / 15 + 0.05:
        assert "failsafe" in phases, (gap_s, phases)
    if gap_s < STALE_S - 0.05:
        assert "failsafe" not in phases, (gap_s, phases)


def test_kill9_each_service_in_turn_during_a_hover(tmp_path: Path) -> None:
    out = tmp_path / "hover"
    rig = RigProcess(out, *HOVER, *RESUME, *HIGH)
    faults = []
    try:
        rig.wait_ready()
        tokens, phases = TokenWatch(rig.session()), PhaseWatch(rig.session())
        assert phases.wait({"hover"}, 0.0, 30.0) is not None, "never hovered"
        for name in ORDER:
            f = inject(rig.pids, tokens, phases, name, signal.SIGKILL, recover={"hover"})
            faults.append(f)
            assert f.new_pid is not None and f.token_back_s is not None, f.as_dict()
            assert f.recovered_s is not None, f"no hover after killing {name}: {f.as_dict()}"
        tokens.close()
        phases.close()
    finally:
        log = rig.close()
    for f in faults:
        print(f.as_dict())
    assert rig.proc.returncode == 0, log[-3000:]
    for f in faults:
        # Detected at once (the process exited), restarted and up again within 5 s on a loaded machine.
        assert f.token_gone_s is not None and f.token_gone_s < 1.0, f.as_dict()
        assert f.token_back_s < 5.0, f.as_dict()
    events = recorded_events(out / "rig.mcap")
    for name in ORDER:
        died, back = _died_and_restarted(events, name)
        assert len(died) == 1 and len(back) == 1, name
        assert event_data(died[0])["exit_code"] == str(-signal.SIGKILL)
    by = {f.service: f for f in faults}
    # No images or no flow for longer than controller.failsafe.stale_periods (5 periods of 15 Hz):
    # the controller goes to failsafe and comes back (auto_resume); a restart quicker than that is
    # not noticed. Which one happened is in the recorded flow stamps.
    for name in ("camera-renderer", "flow-estimator"):
        f = by[name]
        gap_s = _flow_gap(out / "rig.mcap", f)
        print(f"{name}: flow gap {gap_s:.3f} s, phases {f.phases}")
        _check_failsafe_matches_the_gap(gap_s, f.phases)
        assert f.phases[-1] == "hover", f.as_dict()
    # No controller: the new one starts idle and hovers again (often in its first step, with the flow
    # healthy), the plant bridging the gap.
    assert by["controller"].phases[-1] == "hover", by["controller"].as_dict()
    starts = [e for e in events if e.code == "phase.hover" and "idle -> hover" in e.text]
    assert len(starts) == 2  # the first controller's start and its successor's
    _check_command_timeout(out / "rig.mcap", events)
    # The ground station is not in the loop: the flow does not stop or age with it. (A failed image
    # pair, "flow status failed", also happens without any fault: docs/reliability.md, soak.)
    assert set(by["ground-station"].alarms) <= {"flow status failed"}, by["ground-station"].as_dict()
    # The recording shows the story: failsafe phases and the final hover.
    assert [p for _t, p, _a in recorded_phases(out / "rig.mcap")][-1] == "hover"


@pytest.mark.parametrize("victim", ["flow-estimator", "controller"])
def test_kill9_during_a_landing(tmp_path: Path, victim: str) -> None:
    """flow-estimator: failsafe (descend, then the landing again once the flow is back) down to touchdown,
    unless it is back before the flow goes stale. controller: the new controller hovers and lands again
    (scenario.land_at has passed), the plant bridging the gap (its command timeout when the gap exceeds
    0.5 s)."""
    out = tmp_path / victim
    rig = RigProcess(out, "--clock", "realtime", "--set", "scenario.land_at=4", "--duration", "60")
    try:
        rig.wait_ready()
        tokens, phases = TokenWatch(rig.session()), PhaseWatch(rig.session())
        t_land = phases.wait({"landing"}, 0.0, 40.0)
        assert t_land is not None, "never landed"
        # 0.6 s into the landing (about 1.6 m up): well before touchdown.
        time.sleep(max(0.0, t_land + 0.6 - time.monotonic()))  # the fault is timed into the landing
        f = inject(rig.pids, tokens, phases, victim, signal.SIGKILL)
        rig.proc.wait(40)  # the run ends by itself, scenario.stop_after_touchdown after the touchdown
        tokens.close()
        phases.close()
    finally:
        log = rig.close()
    print(f.as_dict())
    assert rig.proc.returncode == 0, log[-3000:]
    assert f.new_pid is not None, f.as_dict()
    assert "stop: touchdown" in log
    events = recorded_events(out / "rig.mcap")
    died, back = _died_and_restarted(events, victim)
    assert len(died) == 1 and len(back) == 1
    recorded = [p for _t, p, _a in recorded_phases(out / "rig.mcap")]
    contact = [c for c in messages(out / "rig.mcap", "rig/vehicle/contact") if c.in_contact]
    assert contact, "no touchdown"
    if victim == "flow-estimator":
        # Back before the flow went stale: the landing goes on; otherwise failsafe (descend) to touchdown.
        gap_s = _flow_gap(out / "rig.mcap", f)
        print(f"flow gap {gap_s:.3f} s, recorded phases {recorded}")
        _check_failsafe_matches_the_gap(gap_s, recorded)
        if "failsafe" in recorded:
            # The land failsafe descends, and resumes the landing when good flow returns (auto_resume):
            # touchdown from either.
            assert recorded[-3:] == ["landing", "failsafe", "touchdown"] or recorded[-4:] == [
                "landing", "failsafe", "landing", "touchdown"], recorded
            alarm = next(a for _t, p, a in recorded_phases(out / "rig.mcap") if p == "failsafe")
            assert "flow stale" in alarm
        else:
            assert recorded[-2:] == ["landing", "touchdown"], recorded
    else:
        _check_command_timeout(out / "rig.mcap", events)
        # The new controller: idle, then hover and landing again (in one step: land_at has passed),
        # then the touchdown.
        t_back = to_ns(back[0].header.stamp)
        after = [e.code for e in events if to_ns(e.header.stamp) >= t_back and e.source == "controller"]
        assert after[:2] == ["phase.hover", "phase.landing"] and "phase.touchdown" in after, after
        assert recorded[-1] == "touchdown", recorded  # (its first status is often already landing)
    assert contact[0].relative_velocity.z < 2.0  # a failsafe descent; a fall from 2 m would hit at 6.3 m/s


def test_recorder_sigkill_loses_at_most_1s_and_the_restarted_recorder_continues(tmp_path: Path) -> None:
    out = tmp_path / "rec"
    # The flight goes on throughout (resume): a failsafe descent to the deck would end the run
    # (scenario.stop_after_touchdown), and a stopping supervisor restarts nothing.
    rig = RigProcess(out, *HOVER, *RESUME, "--set", "flow.mode=oracle")
    try:
        rig.wait_ready()
        tokens = TokenWatch(rig.session())
        time.sleep(3.0)  # let it record: the test is about what a kill loses
        assert rig.proc.poll() is None, rig.proc.stdout.read()[-3000:]
        t_kill_ns = time.time_ns()
        f = inject(rig.pids, tokens, None, "recorder", signal.SIGKILL)
        killed = tmp_path / "killed.mcap"
        shutil.copy(out / "rig.mcap", killed)  # as the kill left it
        assert f.token_back_s is not None
        time.sleep(2.0)  # the restarted recorder records a while
        tokens.close()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    fixed = tmp_path / "recovered.mcap"
    n = recover(killed, fixed)
    last_ns = max(r.log_ns for r in records(fixed))
    lost_s = (t_kill_ns - last_ns) / 1e9
    print(f"recovered {n} messages, lost {lost_s:.3f} s, recorder back after {f.token_back_s:.3f} s")
    assert n > 1000 and lost_s <= 1.0
    # `rig mcap recover` does the same from the command line.
    cli = subprocess.run([".venv/bin/rig", "mcap", "recover", str(killed), str(tmp_path / "cli.mcap")],
                         capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
    assert cli.returncode == 0, cli.stderr
    assert sum(1 for _ in records(tmp_path / "cli.mcap")) == n
    # The restarted recorder wrote rig.1.mcap (never over its predecessor), with the restart event.
    second = out / "rig.1.mcap"
    first_ns = min(r.log_ns for r in records(second))
    assert (first_ns - t_kill_ns) / 1e9 < 5.0
    # (its own restart events were published before it listened: the new recorder says so itself)
    assert "recorder.continued" in [e.code for e in messages(second, "rig/events")]
    # The truncated rig.mcap is still readable by the analysis (up to its last complete chunk).
    assert sum(1 for _ in records(out / "rig.mcap")) >= n


def test_sigstop_is_caught_by_the_liveliness_watch(tmp_path: Path) -> None:
    """A frozen controller keeps its process but loses its Zenoh links after zenoh.lease_ms: the
    supervisor kills it run.liveliness_grace later and restarts it; meanwhile the plant's command
    timeout levels the vehicle and descends slowly."""
    out = tmp_path / "stop"
    # The supervisor judges a service by its token from the token's first coming (the default
    # run.startup_timeout, 60 s, bounds only a service whose token never came).
    # 4 m up: the plant's descent (0.49 m/s^2 from 0.5 s after the freeze) reaches the deck from 2 m
    # after 3.4 s, as long as lease + grace + restart take (3.5 s once: touchdown, no hover to recover).
    rig = RigProcess(out, *HOVER, *RESUME, "--set", "flow.mode=oracle",
                     "--set", "vehicle.initial_position=[0.0, 0.0, -4.0]")
    try:
        rig.wait_ready()
        tokens, phases = TokenWatch(rig.session()), PhaseWatch(rig.session())
        assert phases.wait({"hover"}, 0.0, 30.0) is not None
        t_stop_ns = time.time_ns()
        f = inject(rig.pids, tokens, phases, "controller", signal.SIGSTOP, recover={"hover"})
        tokens.close()
        phases.close()
    finally:
        log = rig.close()
    print(f.as_dict())
    assert rig.proc.returncode == 0, log[-3000:]
    assert f.token_gone_s is not None and f.new_pid is not None and f.recovered_s is not None, f.as_dict()
    # lease 2 s (+ keep-alive slack), then the supervisor's grace of 1 s, then the restart
    assert 1.0 < f.token_gone_s < 4.0, f.as_dict()
    assert f.token_back_s < f.token_gone_s + 1.0 + 5.0, f.as_dict()
    events = recorded_events(out / "rig.mcap")
    unresponsive = [e for e in events if e.code == "service.unresponsive"]
    assert len(unresponsive) == 1 and event_data(unresponsive[0])["service"] == "controller"
    timeout = [e for e in events if e.code == "plant.command_timeout"]
    assert timeout
    thrust = [to_ns(t.header.stamp) for t in messages(out / "rig.mcap", "rig/control/thrust")
              if to_ns(t.header.stamp) < t_stop_ns + 10**8]
    held_s = (to_ns(timeout[0].header.stamp) - max(thrust)) / 1e9
    print(f"plant held the last command {held_s:.3f} s")
    # The plant held the last command for vehicle.command_timeout = 0.5 s (checked at its odom rate).
    assert 0.45 <= held_s <= 0.5 + 0.1, held_s


def test_restart_policies_always_on_failure_limit_and_never(tmp_path: Path) -> None:
    light = ["--clock", "realtime", "--set", "scenario.land_at=-1", "--set", "flow.mode=oracle", "--duration", "60"]
    out = tmp_path / "policies"
    rig = RigProcess(out, *light, "--set", 'services.ground-station.restart="always"',
                     "--set", "services.moving-deck.max_restarts=1")
    try:
        rig.wait_ready()
        tokens = TokenWatch(rig.session())
        # always: even a clean exit (SIGTERM -> exit code 0) is restarted
        f = inject(rig.pids, tokens, None, "ground-station", signal.SIGTERM)
        assert f.new_pid is not None, f.as_dict()
        # on-failure with max_restarts = 1: the first kill is restarted, the second fails the run
        f = inject(rig.pids, tokens, None, "moving-deck", signal.SIGKILL)
        assert f.new_pid is not None, f.as_dict()
        os.kill(rig.pids()["moving-deck"], signal.SIGKILL)
        rig.proc.wait(30)
        tokens.close()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 1, log[-3000:]
    events = recorded_events(out / "rig.mcap")
    gs = [event_data(e) for e in events if e.code == "service.died" and event_data(e)["service"] == "ground-station"]
    assert [d["exit_code"] for d in gs] == ["0"]
    failed = [e for e in events if e.code == "service.failed"]
    assert [event_data(e)["service"] for e in failed] == ["moving-deck"]
    restarts = [event_data(e)["restarts"] for e in events if e.code == "service.restarted"
                and event_data(e)["service"] == "moving-deck"]
    assert restarts == ["1"]

    out = tmp_path / "never"
    rig = RigProcess(out, *light, "--set", 'services.vehicle-plant.restart="never"')
    try:
        rig.wait_ready()
        os.kill(rig.pids()["vehicle-plant"], signal.SIGKILL)
        rig.proc.wait(30)
    finally:
        log = rig.close()
    assert rig.proc.returncode == 1, log[-3000:]
    events = recorded_events(out / "rig.mcap")
    assert [e.code for e in events if e.code.startswith("service.")] == ["service.failed"]


# ---------------------------------------------------------------- link cut in the multi-host setup


def _status_after(mcap: Path, after_ns: int, phases: set[str], timeout: float) -> int | None:
    """Stamp of the first recorded controller status in `phases` stamped after `after_ns`, reading
    the recording while the recorder writes it (complete chunks, every recorder.chunk_seconds)."""
    from protocol import codec
    from protocol import messages as m

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if mcap.exists():
            for r in records(mcap, ["rig/controller/status"]):
                st = codec.decode(m.ControllerStatus, r.data)
                if to_ns(st.header.stamp) > after_ns and st.phase in phases:
                    return to_ns(st.header.stamp)
        time.sleep(0.5)  # polling a file another process writes
    return None


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="network namespaces need root and iproute2")
def test_link_cut_of_2s_between_namespaces(topology, router, tmp_path: Path) -> None:  # noqa: F811
    """tests/test_multihost.py's three namespaces behind the TLS router; the control namespace's link
    (the controller's only way to the rig) is down for 2 s during a real-time hover. No command reaches
    the plant: its command timeout; no flow reaches the controller: failsafe; when the link is back
    the rig hovers again, with the same controller when its Zenoh session outlived the cut, or a
    restarted one when the lease (zenoh.lease_ms = 2 s) expired first (both documented)."""
    out = tmp_path / "cut"
    cfg = rig_config(topology, tmp_path / "rig.toml")
    rig = rig_up(topology, cfg, out, "--clock", "realtime", "--duration", "90", "--set", "scenario.land_at=-1",
                 "--set", "controller.failsafe.auto_resume=true", "--set", "vehicle.initial_position=[0.0, 0.0, -2.5]")
    # The ground namespace's end of the control link (10.77.2.1): cut there, the control namespace keeps
    # its routes (a default route through a link set down would be gone when it comes back).
    addrs = subprocess.run(["ip", "-n", topology.ground, "-o", "-4", "addr", "show"], capture_output=True, text=True,
                           check=True).stdout.splitlines()
    link = next(line.split()[1] for line in addrs if " 10.77.2.1/" in line)
    try:
        t_hover = _status_after(out / "rig.mcap", 0, {"hover"}, 60.0)
        assert t_hover is not None, "never hovered"
        pid_before = json.loads((out / "processes.json").read_text())["services"]["controller"]
        t_cut_ns = time.time_ns()
        _ip("-n", topology.ground, "link", "set", link, "down")
        time.sleep(2.0)  # the fault is a 2 s outage
        _ip("-n", topology.ground, "link", "set", link, "up")
        t_up_ns = time.time_ns()
        t_back = _status_after(out / "rig.mcap", t_up_ns, {"hover"}, 30.0)
        pid_after = json.loads((out / "processes.json").read_text())["services"]["controller"]
    finally:
        subprocess.run(["ip", "-n", topology.ground, "link", "set", link, "up"], capture_output=True)
        rig.send_signal(signal.SIGINT)
        log = finished(rig, 60)
    assert rig.returncode == 0, log[-3000:]
    assert t_back is not None, "no hover after the cut"
    events = recorded_events(out / "rig.mcap")
    codes = [e.code for e in events if to_ns(e.header.stamp) >= t_cut_ns]
    assert "plant.command_timeout" in codes  # no commands reached the plant during the cut
    phases = [p for t, p, _a in recorded_phases(out / "rig.mcap") if t * 1e9 >= t_cut_ns]
    print(f"link cut 2 s: controller {'restarted' if pid_after != pid_before else 'kept'}; phases {phases}; "
          f"hover again {(t_back - t_up_ns) / 1e9:.2f} s after the link came back; events {codes}")
    if pid_after != pid_before:
        assert "service.unresponsive" in codes or "service.died" in codes
    # What the controller published during the cut is not in the recording when its transport to the
    # router was reset (Zenoh's reliability is per link); the phase events that did arrive say hover.
    assert [c for c in codes if c.startswith("phase.")][-1] == "phase.hover", codes


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


# ---------------------------------------------------------------- restart time (issue 15)

RESTART_SERVICES = ("moving-deck", "vehicle-plant", "camera-renderer", "flow-estimator", "controller",
                    "ground-station", "recorder")


def test_restart_after_kill9_within_1s_median_of_5_per_service(tmp_path: Path) -> None:
    """kill -9 of every service in turn, 5 rounds, during a real-time hover: the restarted service
    answers on rig/param/<service>, and its stream is back in the recording (the recorder: its new
    file), within 1 s, median of 5 per service. Each kill waits for the service's standby to be ready
    (bench/restart.py prints median and p90, also without standbys and beside CPU hogs)."""
    import statistics

    from rig.tools.faults import kill_for_restart, recorded_back_s, wait_publishing

    out = tmp_path / "restart"
    rig = RigProcess(out, *HOVER, *RESUME, *HIGH, "--set", 'controller.failsafe.behaviour="hold"',
                     "--set", "scenario.stop_after_touchdown=-1", "--set", "run.startup_timeout=60",
                     *[a for s in RESTART_SERVICES for a in ("--set", f"services.{s}.max_restarts=50")])
    kills = []
    try:
        rig.wait_ready(90.0)
        tokens, standbys = TokenWatch(rig.session()), TokenWatch(rig.session(), "rig/standby/*")
        for _ in range(5):
            for name in RESTART_SERVICES:
                assert rig.proc.poll() is None, rig.proc.stdout.read()[-3000:]
                kills.append(kill_for_restart(rig.pids, rig.session(), tokens, standbys, name, 120.0))
                # the next kill from a running rig: the restarted service publishing again
                kills[-1]["publishing"] = wait_publishing(rig.session(), name, kills[-1]["wall_ns"], 60.0)
                print(kills[-1])
        tokens.close()
        standbys.close()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    files = sorted(out.glob("rig*.mcap"))
    for k in kills:
        assert k["new_pid"] is not None and k["answer_s"] is not None and k["publishing"], k
        k["recorded_back_s"] = recorded_back_s(files, k["service"], k["wall_ns"])
    for name in RESTART_SERVICES:
        rows = [k for k in kills if k["service"] == name]
        answer = statistics.median(k["answer_s"] for k in rows)
        recorded = [k["recorded_back_s"] for k in rows if k["recorded_back_s"] is not None]
        print(f"{name}: standby ready {sum(k['standby_ready'] for k in rows)}/5, answering after "
              f"{sorted(round(k['answer_s'], 3) for k in rows)}, in the recording after "
              f"{sorted(round(x, 3) for x in recorded)}")
        assert answer < 1.0, (name, rows)
        if name != "ground-station":  # (it publishes nothing at a steady rate)
            assert len(recorded) == 5 and statistics.median(recorded) < 1.0, (name, rows)
