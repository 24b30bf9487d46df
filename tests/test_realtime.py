"""Real-time process settings (rig.runtime.realtime) on real rig processes: the scheduling policy and priority
of every thread as the config asked, read back from the kernel; the fallback where the policy is not
permitted (a service started without CAP_SYS_NICE and CAP_IPC_LOCK); affinity; lockstep untouched."""

from __future__ import annotations

import json
import os
import resource
import signal
import time
from pathlib import Path

import pytest

from rig.config import ConfigError, load
from rig.runtime.realtime import parse_cpus
from rig.services import interface
from tests.conftest import RigProcess

POLICY = {os.SCHED_OTHER: "other", os.SCHED_FIFO: "fifo", os.SCHED_RR: "rr"}
# The controller starts behind this prefix: root without the two capabilities (the bounding set is
# what an exec'd root process keeps), so as an unprivileged user would be.
NO_CAPS = '["setpriv", "--bounding-set", "-sys_nice,-ipc_lock"]'
CAP_SYS_NICE = 23


def test_cpu_lists_parse_as_taskset_takes_them() -> None:
    assert parse_cpus("") == set()
    assert parse_cpus("1") == {1}
    assert parse_cpus("0-2") == {0, 1, 2}
    assert parse_cpus("0, 2-3") == {0, 2, 3}
    for bad in ("a", "1-", "3-1", "1,,2", "-1"):
        with pytest.raises(ValueError):
            parse_cpus(bad)


@pytest.mark.parametrize("item, key", [
    ('services.controller.cpus="0-x"', "services.controller.cpus"),
    ('services.vehicle-plant.sched="deadline"', "services.vehicle-plant.sched"),
    ("services.flow-estimator.priority=100", "services.flow-estimator.priority"),
    ("services.recorder.nice=-21", "services.recorder.nice"),
    ('realtime.gc="off"', "realtime.gc"),
    ("realtime.runaway_s=-1", "realtime.runaway_s"),
])
def test_bad_realtime_keys_fail_at_load_naming_the_key(item: str, key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        load(sets=[item])


def _threads(pid: int) -> list[tuple[str, int, int, set[int]]]:
    """(policy, rt priority, nice, CPUs) of every thread of a process, from the kernel."""
    out = []
    for tid in sorted(int(t) for t in os.listdir(f"/proc/{pid}/task")):
        try:
            out.append((POLICY.get(os.sched_getscheduler(tid), "?"), os.sched_getparam(tid).sched_priority,
                        os.getpriority(os.PRIO_PROCESS, tid), os.sched_getaffinity(tid)))
        except ProcessLookupError:
            continue
    return out


def _param(rig: RigProcess, service: str) -> dict:
    replies = list(rig.session().get(f"rig/param/{service}", timeout=5.0))
    return json.loads(next(r.ok.payload.to_bytes() for r in replies if r.ok is not None))


def _may_raise_priority() -> bool:
    """Whether this test's own process holds CAP_SYS_NICE or an RLIMIT_RTPRIO (capget, not by trying)."""
    import ctypes

    class Header(ctypes.Structure):
        _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]

    class Data(ctypes.Structure):
        _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32), ("inheritable", ctypes.c_uint32)]

    hdr, data = Header(0x20080522, 0), (Data * 2)()
    assert ctypes.CDLL(None, use_errno=True).capget(ctypes.byref(hdr), data) == 0
    return bool(data[0].effective >> CAP_SYS_NICE & 1) or resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0


def test_real_time_rig_runs_each_service_at_its_configured_policy_and_falls_back_without_rights(
        tmp_path: Path) -> None:
    privileged = _may_raise_priority()
    cpus = sorted(os.sched_getaffinity(0))
    rig = RigProcess(tmp_path / "run", "--clock", "realtime", "--duration", "60", "--set", "scenario.land_at=-1",
                     "--set", "flow.mode=oracle", "--without", "ground-station",
                     "--set", f"services.controller.command={NO_CAPS}", "--set", "services.controller.nice=3",
                     "--set", 'services.moving-deck.sched="rr"', "--set", "services.moving-deck.priority=33",
                     "--set", f'services.moving-deck.cpus="{cpus[-1]}"')
    try:
        rig.wait_ready()
        pids = rig.pids()
        seen = {name: _threads(pid) for name, pid in pids.items()}
        sup = json.loads((tmp_path / "run" / "processes.json").read_text())["supervisor"]
        sup_policy = os.sched_getscheduler(sup)  # its main thread
        sup_prio = os.sched_getparam(sup).sched_priority
        params = {name: _param(rig, name) for name in pids}
        # The collector runs in the plant's idle time once 700 allocations are pending: wait for one
        # (a condition polled on the service's own counters, 30 s at most).
        deadline = time.monotonic() + 30.0
        while sum(params["vehicle-plant"]["process"]["gc"]["idle_collections"]) == 0 and time.monotonic() < deadline:
            time.sleep(0.2)
            params["vehicle-plant"] = _param(rig, "vehicle-plant")
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]
    expected = {
        "vehicle-plant": ("fifo", interface("vehicle-plant").sched.priority, None),
        "flow-estimator": ("fifo", interface("flow-estimator").sched.priority, None),
        "moving-deck": ("rr", 33, None),
        "recorder": ("fifo", interface("recorder").sched.priority, None),
        # no CAP_SYS_NICE: SCHED_FIFO refused, the normal policy at its nice level (raising it is allowed)
        "controller": ("other", 0, 3),
    }
    if not privileged:  # then every fifo/rr service falls back to its nice level where that is allowed
        expected["vehicle-plant"] = ("other", 0, None)
        expected["moving-deck"] = ("other", 0, None)
        expected["flow-estimator"] = ("other", 0, None)
        expected["recorder"] = ("other", 0, None)
    for name, threads in seen.items():
        print(name, sorted({t[:3] for t in threads}), f"{len(threads)} threads")
        policy, prio, nice = expected[name]
        assert len(threads) > 3, (name, threads)  # the interpreter and Zenoh's runtime
        for t in threads:
            assert t[0] == policy and t[1] == prio, (name, t)
            if nice is not None:
                assert t[2] == nice, (name, t)
    assert all(t[3] == {cpus[-1]} for t in seen["moving-deck"]), seen["moving-deck"]
    assert all(t[3] == set(cpus) for t in seen["vehicle-plant"])
    # the supervisor: SCHED_FIFO realtime.supervisor_priority (40), its children start at the normal policy
    if privileged:
        assert sup_policy == os.SCHED_FIFO | os.SCHED_RESET_ON_FORK and sup_prio == 40, (sup_policy, sup_prio)
    else:
        assert sup_policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_OTHER, sup_policy
    # the answers of rig/param/<service> say the same, and why the controller fell back
    ctl = params["controller"]["process"]
    assert ctl["sched"]["requested"] == "fifo" and ctl["sched"]["applied"] == "other", ctl
    assert "SCHED_FIFO not permitted" in ctl["sched"]["fallback"], ctl
    assert ctl["mlockall"]["applied"] is False and "mlockall refused" in ctl["mlockall"]["error"], ctl
    assert set(ctl["threads_now"]) == {"other/nice 3"}, ctl
    plant = params["vehicle-plant"]["process"]
    assert plant["sched"]["applied"] == ("fifo" if privileged else "other"), plant
    assert plant["mlockall"]["applied"] is privileged, plant
    assert plant["gc"]["mode"] == "idle" and plant["gc"]["frozen_objects"] > 1000, plant
    # the garbage collector ran in idle time, not only at its (raised) automatic threshold
    assert sum(plant["gc"]["idle_collections"]) > 0, plant["gc"]
    logs = (tmp_path / "run" / "logs" / "controller.log").read_text()
    assert "realtime fallback: SCHED_FIFO not permitted" in logs and "mlockall refused" in logs


def test_lockstep_keeps_the_normal_policy(tmp_path: Path) -> None:
    rig = RigProcess(tmp_path / "run", "--duration", "3000", "--set", "scenario.land_at=-1",
                     "--set", "flow.mode=oracle", "--without", "ground-station")
    try:
        rig.wait_ready()
        seen = {name: _threads(pid) for name, pid in rig.pids().items()}
        answer = _param(rig, "vehicle-plant")
    finally:
        rig.close(signal.SIGINT)
    for name, threads in seen.items():
        assert threads and all(t[:3] == ("other", 0, 0) for t in threads), (name, threads)
    assert answer["process"] == {}
