"""Lockstep services forked by the supervisor (run.fork_start): separate OS processes, supervised
as spawned ones are, the same stream as in-process."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.conftest import ROOT, RigProcess, pid_alive, run_rig, summary, topic_digests

ARGS = ("--clock", "lockstep", "--set", "flow.mode=oracle")


def _ppid(pid: int) -> int:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(next(line.split()[1] for line in status.splitlines() if line.startswith("PPid:")))


def test_forked_services_are_children_and_a_killed_one_fails_the_run(tmp_path: Path) -> None:
    rig = RigProcess(tmp_path / "run", *ARGS, "--set", "scenario.land_at=-1", "--duration", "600")
    try:
        rig.wait_ready()
        pids = rig.pids()
        assert len(pids) == 6 and len(set(pids.values())) == 6, pids
        for name, pid in pids.items():
            assert _ppid(pid) == rig.proc.pid, name
            # Forked, not a new interpreter: the command line is the supervisor's.
            assert b"rig.supervise.runner" not in Path(f"/proc/{pid}/cmdline").read_bytes(), name
            assert os.getsid(pid) == pid, f"{name} is not in a session of its own"
        os.kill(pids["vehicle-plant"], signal.SIGKILL)
        code = rig.proc.wait(timeout=60)
        out = rig.close()
    finally:
        for pid in rig.pids().values():
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)
        rig.close()
    assert code == 1, out
    errors = " ".join(summary(tmp_path / "run")["run"]["errors"])
    assert "vehicle-plant" in errors, errors


def test_forked_and_spawned_services_record_the_same_stream(tmp_path: Path) -> None:
    runs = {}
    for fork in ("true", "false"):
        out = tmp_path / fork
        t0 = time.monotonic()
        proc = run_rig(out, *ARGS, "--set", f"run.fork_start={fork}", "--duration", "4")
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        runs[fork] = (topic_digests(out / "rig.mcap"), time.monotonic() - t0)
        logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
        assert "Traceback" not in logs
        assert summary(out)["run"]["ok"]
    forked_digests, spawned_digests = runs["true"][0], runs["false"][0]
    assert forked_digests == spawned_digests
    assert len(forked_digests) >= 10, forked_digests
    print(f"rig up (4 s, lockstep): forked {runs['true'][1]:.2f} s, spawned {runs['false'][1]:.2f} s")


CHECK = """
import threading, zenoh
from rig.supervise import forked
forked.preload()
print(repr(forked.why_not()))
stop = threading.Event()
th = threading.Thread(target=stop.wait)
th.start()
print(repr(forked.why_not()))
stop.set()
th.join()
zenoh.open(zenoh.Config()).close()  # its runtime's threads stay
print(repr(forked.why_not()))
"""


def test_no_fork_once_a_thread_runs() -> None:
    # In a fresh interpreter: this one may have opened a Zenoh session already.
    proc = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    after_preload, with_thread, after_zenoh = proc.stdout.splitlines()
    assert after_preload == "''"  # what the supervisor imports before forking starts no thread
    assert "1 threads running" in with_thread
    assert "native threads running" in after_zenoh


def test_in_process_observers_in_a_child_record_the_same_stream(tmp_path: Path) -> None:
    digests = {}
    for fork in ("true", "false"):
        out = tmp_path / fork
        proc = run_rig(out, *ARGS, "--in-process", "--set", f"run.fork_start={fork}", "--duration", "4")
        assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
        in_child = "observers in a child process" in proc.stderr
        assert in_child == (fork == "true"), proc.stderr[-3000:]
        assert summary(out)["run"]["ok"]
        assert (out / "ground.rrd").stat().st_size > 10_000
        digests[fork] = topic_digests(out / "rig.mcap")
    assert digests["true"] == digests["false"]
    assert len(digests["true"]) >= 10, digests["true"]


PARENT = """
import sys
from pathlib import Path
from rig.config import load
from rig.supervise.supervisor import Supervisor
cfg = load(None, ["flow.mode=oracle", "run.duration=2.0"])
code = Supervisor(cfg, Path(sys.argv[1]), in_process=True).run()
print(code, "rerun" in sys.modules)
"""


READ_BACK = """
import json, sys
from pathlib import Path
from rig.config import load
from rig.record import analysis
from rig.record.summary import SUMMARY_TOPICS, summarize
from rig.supervise.supervisor import Supervisor
messages_of, reads = analysis.messages_of, []
analysis.messages_of = lambda *a: reads.append(a) or messages_of(*a)
cfg = load(None, ["flow.mode=oracle", "run.duration=3.0"])
out = Path(sys.argv[1])
sup = Supervisor(cfg, out, in_process=True)
sup.read_back = ("rig/control/thrust", "rig/vehicle/imu")
assert sup.run() == 0
assert not reads, "the recording was read back"
topics = sorted({*SUMMARY_TOPICS, *sup.read_back})
from_file = messages_of(out / "rig.mcap", topics)
assert sorted(sup.messages) == topics, sorted(sup.messages)
for t in topics:
    assert sup.messages[t] == from_file[t], t
written = json.loads((out / "summary.json").read_text())
again = json.loads(json.dumps(summarize(out / "rig.mcap", json.loads((out / "config.resolved.json").read_text())),
                              sort_keys=True, default=str))
written.pop("run")
assert written == again
print(json.dumps({t: len(v) for t, v in sup.messages.items()}))
"""


def test_in_process_read_back_from_the_bus_is_what_the_recording_holds(tmp_path: Path) -> None:
    # With the observers in a child, the parent takes the summary's messages (and a caller's) from its
    # bus while the child writes rig.mcap: the same messages in the same order as read from the file.
    proc = subprocess.run([sys.executable, "-c", READ_BACK, str(tmp_path / "run")], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    counts = json.loads(proc.stdout.splitlines()[-1])
    assert counts["rig/vehicle/odom"] > 300 and counts["rig/control/thrust"] > 30, counts


def test_in_process_parent_never_imports_rerun(tmp_path: Path) -> None:
    # Rerun's import starts threads: in the parent it would be in every later fork, and on the loop's path.
    proc = subprocess.run([sys.executable, "-c", PARENT, str(tmp_path / "run")], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.split() == ["0", "False"], proc.stdout + proc.stderr[-2000:]
    assert (tmp_path / "run" / "ground.rrd").stat().st_size > 10_000


def test_signals_to_a_forked_process_that_ended_are_no_error() -> None:
    # A service that ends on its own while the stop signals everyone: the stop must go on (it raised
    # ProcessLookupError once, between the reap and the return code, and left the rest running).
    from rig.supervise.forked import ForkedProcess

    pid = os.fork()
    if pid == 0:
        os._exit(3)
    proc = ForkedProcess(pid, ["x"])
    proc.send_signal(0)  # alive or a zombie: still ours, no error
    proc.start_reaper()
    assert proc.wait(30) == 3
    proc.send_signal(signal.SIGTERM)  # reaped: nothing sent (the pid may belong to another process now)
    proc.kill()
    assert proc.poll() == 3
