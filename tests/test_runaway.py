"""A runaway thread at a real-time policy (realtime.runaway_s, RLIMIT_RTTIME): it ends its process, with
every thread's traceback in the log, and the supervisor restarts the service while the rest of the rig
flies on. The kernel's real-time throttling is off on some machines (this one's: sched_rt_runtime_us =
its period), and then nothing else would ever take the CPU back from such a thread."""

from __future__ import annotations

import itertools
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest

from protocol import codec
from protocol import messages as m
from protocol.topics import CONTROLLER_STATUS
from rig.record.analysis import messages
from rig.runtime import wire
from rig.runtime.ros2_graph import zenoh_key
from tests.conftest import RigProcess, summary
from tests.test_realtime import _may_raise_priority, _param

ROOT = Path(__file__).resolve().parents[1]

PROBE = textwrap.dedent("""
    import json, sys, time
    from rig.runtime import realtime
    sched = realtime.set_policy("fifo", 10, 0)
    guard = realtime.runaway_guard(float(sys.argv[2])) if sched["applied"] == "fifo" else {"applied": False}
    print(json.dumps({"sched": sched["applied"], "guard": guard}), flush=True)

    def runaway():
        return sum(range(10**14))  # one C call that never sleeps

    def bursts(cpu_s):
        # as a busy service: 50 ms of work, then a sleep, for cpu_s in all
        t_end = time.process_time() + cpu_s
        while time.process_time() < t_end:
            t = time.process_time()
            while time.process_time() - t < 0.05:
                pass
            time.sleep(0.001)

    if sys.argv[1] == "runaway":
        runaway()
    else:
        bursts(float(sys.argv[3]))
        print("done", flush=True)
""")


def _probe(mode: str, limit_s: float, work_s: float = 0.0) -> tuple[subprocess.CompletedProcess[str], dict]:
    proc = subprocess.run([sys.executable, "-c", PROBE, mode, str(limit_s), str(work_s)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    return proc, json.loads(proc.stdout.splitlines()[0])


def test_only_a_thread_that_never_sleeps_ends_its_process() -> None:
    limit = 0.3
    # Work in 50 ms bursts with a sleep between them, four times the limit in all: the count restarts at
    # every sleep, so it runs to its end.
    busy, report = _probe("bursts", limit, 4 * limit)
    if not _may_raise_priority():
        assert report["sched"] == "other" and report["guard"]["applied"] is False, report
        return
    assert report["guard"]["applied"] is True, report
    assert report["guard"]["rlimit_rttime_us"] == [300_000, 1_300_000], report
    assert busy.returncode == 0 and "done" in busy.stdout, (busy.returncode, busy.stderr[-2000:])
    # The same process without a sleep: SIGXCPU at the limit, its traceback on stderr.
    t0 = time.monotonic()
    spun, report = _probe("runaway", limit)
    took = time.monotonic() - t0
    assert report["guard"]["applied"] is True, report
    assert spun.returncode == -signal.SIGXCPU, (spun.returncode, spun.stderr[-2000:])
    assert "line" in spun.stderr and "in runaway" in spun.stderr, spun.stderr[-2000:]
    assert took >= limit, took  # not before the limit
    print(f"runaway ended after {took:.2f} s (limit {limit} s, process start included)")


@pytest.mark.parametrize("spins", [True, False], ids=["spins", "waits"])
def test_the_watch_counts_a_callback_s_cpu_not_its_wait(spins: bool) -> None:
    """RunawayWatch: a callback that has run 0.4 s on the CPU is seen at 0.1 s of CPU or more (a share of
    a quarter of a CPU is enough); one that waits as long has used next to none."""
    from rig.runtime.realtime import RunawayWatch

    busy = {"since": 0, "ident": 0}
    watch = RunawayWatch(lambda: (busy["since"], busy["ident"]), 0.1)
    started, done = threading.Event(), threading.Event()

    def callback() -> None:
        busy["since"], busy["ident"] = time.monotonic_ns(), threading.get_ident()
        started.set()
        if spins:
            while not done.is_set():
                pass
        else:
            done.wait()
        busy["since"] = 0

    th = threading.Thread(target=callback)
    assert watch.look() == 0  # no callback
    th.start()
    started.wait()
    assert watch.look() == 0  # first seen: counted from here
    time.sleep(0.4)  # (the callback's length)
    used = watch.look()
    done.set()
    th.join()
    print(f"{'spinning' if spins else 'waiting'} callback: {used / 1e9:.3f} s of CPU seen in 0.4 s")
    if spins:
        assert used >= watch.limit_ns, used
    else:
        assert used < 0.02e9, used
    assert watch.look() == 0  # done


@pytest.mark.parametrize("kind", ["native", "python"])
def test_a_runaway_service_is_ended_and_restarted_while_the_vehicle_hovers(tmp_path: Path, kind: str) -> None:
    """The flow estimator runs away at SCHED_FIFO 60 (tests/runaway_wrapper.py): a thread stuck in a native
    call that holds the interpreter lock (RLIMIT_RTTIME's case), or a callback looping in Python while
    Zenoh's threads keep taking the lock from it (RunawayWatch's case: each hand-off is a sleep, which
    RLIMIT_RTTIME counts as one). The controller, above it, keeps flying (a failsafe on stale flow is
    allowed, it is what the flow's loss calls for); the estimator ends by SIGXCPU after
    realtime.runaway_s, its standby takes over, the hover resumes."""
    limit = 1.0
    trigger = tmp_path / "run-away-now"
    wrapper = json.dumps([sys.executable, str(ROOT / "tests" / "runaway_wrapper.py"), str(trigger)])
    out = tmp_path / "run"
    rig = RigProcess(out, "--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "60",
                     "--set", "flow.mode=oracle", "--without", "ground-station",
                     "--set", f"services.flow-estimator.command={wrapper}",
                     "--set", f"realtime.runaway_s={limit}")
    statuses: list[tuple[float, str]] = []
    lock = threading.Lock()

    def on_status(sample: object) -> None:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None  # type: ignore[attr-defined]
        meta = wire.unpack(att, CONTROLLER_STATUS)
        if meta is None or meta.src != "controller":
            return
        st = codec.decode(m.ControllerStatus, sample.payload.to_bytes())  # type: ignore[attr-defined]
        with lock:
            statuses.append((time.monotonic(), st.phase))

    try:
        rig.wait_ready()
        privileged = _may_raise_priority()
        rig.wait_alive(["flow-estimator", "controller"])
        guard = _param(rig, "flow-estimator")["process"]["runaway"]
        if not privileged:  # no SCHED_FIFO, nothing to guard: the report says so
            assert guard["applied"] is False and "normal policy" in guard["error"], guard
            return
        assert guard["applied"] is True and guard["seconds"] == limit, guard
        # The restart promotes the estimator's standby (a new process would run the wrapper again).
        rig.wait_alive([], 60.0, key="rig/standby/flow-estimator")
        sub = rig.session().declare_subscriber(zenoh_key(CONTROLLER_STATUS), on_status)
        old = rig.pids()["flow-estimator"]
        t_trigger = time.monotonic()
        (tmp_path / "kind").write_text(kind)
        os.replace(tmp_path / "kind", trigger)  # (whole, as the wrapper reads it)
        deadline = t_trigger + 60.0
        while rig.pids().get("flow-estimator") in (old, None) and time.monotonic() < deadline:
            time.sleep(0.1)  # processes.json, rewritten by the supervisor at the restart
        t_restart = time.monotonic()
        assert rig.pids().get("flow-estimator") not in (old, None), "the runaway estimator was not replaced"
        # Hovering again on the new estimator's flow (a condition polled, 30 s at most).
        while time.monotonic() < t_restart + 30.0:
            with lock:
                if statuses and statuses[-1][1] == "hover" and statuses[-1][0] > t_restart + 1.0:
                    break
            time.sleep(0.1)
        sub.undeclare()
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    print(f"runaway triggered; a new estimator after {t_restart - t_trigger:.2f} s (limit {limit} s)")
    assert t_restart - t_trigger >= limit, "replaced before the limit: not the runaway guard"
    with lock:
        window = [s for s in statuses if s[0] >= t_trigger]
    assert window and window[-1][1] == "hover", window[-5:]
    # The controller ran throughout: it is above the runaway, which holds one of the CPUs.
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(window)]
    assert max(gaps) < 1.0, max(gaps)
    assert set(p for _t, p in window) <= {"hover", "failsafe"}, set(p for _t, p in window)
    events = [e for e in messages(out / "rig.mcap", "rig/events") if e.code.startswith("service.")]
    assert [e.code for e in events] == ["service.died", "service.restarted"], events
    assert "SIGXCPU" in events[0].text and "runaway_s" in events[0].text, events[0].text
    assert {kv.key: kv.value for kv in events[0].data}["exit_code"] == str(-signal.SIGXCPU), events[0]
    assert {kv.key: kv.value for kv in events[1].data}["standby"] == "True", events[1]
    est_log = (out / "logs" / "flow-estimator.log").read_text()
    assert "runaway guard: a thread that runs 1 s without sleeping" in est_log, est_log[-2000:]
    assert ("in python_runaway" if kind == "python" else "in runaway") in est_log, est_log[-3000:]
    assert "runaway_wrapper.py" in est_log, est_log[-3000:]
    if kind == "python":
        assert "realtime: runaway: a callback has used" in est_log, est_log[-3000:]
    assert summary(out)["run"]["ok"], summary(out)["run"]
