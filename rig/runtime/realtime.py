"""Real-time settings of a service process, as real-time Linux systems use them: the scheduling
policy and priority of every thread (SCHED_FIFO / SCHED_RR, or a nice level), memory locked
(mlockall), CPU affinity, the garbage collector kept off the hot path, and a bound on a runaway
thread at a real-time policy (RLIMIT_RTTIME: runaway_guard).

rig.supervise.runner applies them once the service is up (after its setup, before its loop), in real time
only: lockstep runs keep the kernel's and Python's defaults. Every setting that is not permitted
falls back (fifo/rr to the nice level, a nice level to the current one, no lock, no affinity) and
says so in the log and in the report that `rig/param/<service>` answers (key "process").

Threads: on Linux sched_setscheduler() changes one thread, and a new thread inherits its creator's
policy. A service is up once its Zenoh session runs (its threads deliver the messages, and with
direct delivery run the callbacks), so the policy is set on every thread of the process,
/proc/self/task, Zenoh's included, all at the same priority: within the process the executor never
preempts the threads that bring it its inputs (the interpreter lock serialises them anyway), and
threads started later (Zenoh's, the service's) inherit it. SCHED_RESET_ON_FORK is not used: the
kernel applies it to new threads too.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import faulthandler
import gc
import logging
import os
import resource
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger("rig.realtime")

POLICIES = {"fifo": os.SCHED_FIFO, "rr": os.SCHED_RR, "other": os.SCHED_OTHER}
POLICY_NAMES = {v: k for k, v in POLICIES.items()} | {getattr(os, "SCHED_BATCH", 3): "batch",
                                                       getattr(os, "SCHED_IDLE", 5): "idle"}
MCL_CURRENT, MCL_FUTURE = 1, 2
YOUNG_MIN = 700  # gc = idle: collect in idle time once this many (net) allocations are pending (Python's threshold)
OLD_EVERY = 10  # as Python: generation n+1 once n was collected this many times


def parse_cpus(text: str) -> set[int]:
    """A CPU list as `taskset -c` takes it ("1", "0-1", "0,2-3"); "" = no restriction (empty set)."""
    cpus: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        if not part:
            if text.strip():
                raise ValueError(f"empty item in CPU list {text!r}")
            continue
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"not a CPU list: {text!r} (expected e.g. \"1\", \"0-1\", \"0,2\")")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f"decreasing CPU range {part!r}")
        cpus.update(range(a, b + 1))
    return cpus


def thread_ids(pid: int | str = "self") -> list[int]:
    try:
        return sorted(int(t) for t in os.listdir(f"/proc/{pid}/task"))
    except FileNotFoundError:
        return []


def thread_sched(tid: int) -> tuple[str, int, int]:
    """(policy, rt priority, nice) of one thread."""
    policy = os.sched_getscheduler(tid) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
    return POLICY_NAMES.get(policy, str(policy)), os.sched_getparam(tid).sched_priority, \
        os.getpriority(os.PRIO_PROCESS, tid)


def sched_summary(pid: int | str = "self") -> dict[str, int]:
    """How many threads of the process run each "policy/priority/nice" (read back from the kernel)."""
    out: dict[str, int] = {}
    for tid in thread_ids(pid):
        try:
            p, prio, nice = thread_sched(tid)
        except (ProcessLookupError, PermissionError):
            continue  # the thread ended meanwhile
        key = f"{p}/{prio}" if p in ("fifo", "rr") else f"{p}/nice {nice}"
        out[key] = out.get(key, 0) + 1
    return out


def _each_thread(fn: Any) -> int:
    """fn(tid) on every thread of this process, twice over the list (a thread created meanwhile by one
    not yet changed would have inherited the old setting); the number of threads changed."""
    done: set[int] = set()
    for _ in range(2):
        for tid in thread_ids():
            if tid in done:
                continue
            try:
                fn(tid)
            except ProcessLookupError:
                continue
            done.add(tid)
    return len(done)


def _errname(exc: OSError) -> str:
    return errno.errorcode.get(exc.errno, str(exc.errno)) if exc.errno is not None else str(exc)


def set_policy(policy: str, priority: int, nice: int) -> dict[str, Any]:
    """Every thread to `policy` (fifo, rr: at `priority`), falling back to the normal policy at `nice`."""
    out: dict[str, Any] = {"requested": policy, "priority": priority if policy != "other" else 0,
                           "nice_requested": nice, "fallback": ""}
    if policy in ("fifo", "rr"):
        param = os.sched_param(priority)
        try:
            out["threads"] = _each_thread(lambda tid: os.sched_setscheduler(tid, POLICIES[policy], param))
            out["applied"] = policy
            with contextlib.suppress(PermissionError):  # (ignored under fifo / rr; a standby's raised level)
                _each_thread(lambda tid: os.setpriority(os.PRIO_PROCESS, tid, nice))
            return out
        except PermissionError as exc:
            out["fallback"] = (f"SCHED_{policy.upper()} not permitted ({_errname(exc)}: "
                               "no CAP_SYS_NICE, RLIMIT_RTPRIO "
                               f"{_rlimit('RLIMIT_RTPRIO')}): normal policy at nice {nice} instead")
            # back to the normal policy on any thread already changed
            _each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                         if os.sched_getscheduler(tid) != os.SCHED_OTHER else None)
    else:
        _each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                     if os.sched_getscheduler(tid) != os.SCHED_OTHER else None)
    out["applied"] = "other"
    out["priority"] = 0
    try:
        out["threads"] = _each_thread(lambda tid: os.setpriority(os.PRIO_PROCESS, tid, nice))
        out["nice"] = nice
    except PermissionError as exc:
        now = os.getpriority(os.PRIO_PROCESS, 0)
        reason = (f"nice {nice} not permitted ({_errname(exc)}: no CAP_SYS_NICE, "
                  f"RLIMIT_NICE {_rlimit('RLIMIT_NICE')}): stays at {now}")
        out["fallback"] = f"{out['fallback']}; {reason}" if out["fallback"] else reason
        out["nice"] = now
        out["threads"] = len(thread_ids())
    return out


STANDBY_NICE = 5
CAP_SYS_NICE = 23


def may_raise_priority() -> bool:
    """Whether this process holds CAP_SYS_NICE (it can lower a nice level it raised, and use fifo/rr)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("CapEff:"):
            return bool(int(line.split()[1], 16) >> CAP_SYS_NICE & 1)
    return False


def standby_start(cfg: dict[str, Any]) -> str:
    """A standby's own start-up (imports, session) at nice STANDBY_NICE, beside a running rig, where it
    can take its settings back at the go (CAP_SYS_NICE); called before it starts any thread."""
    if not (cfg.get("realtime") or {}).get("enabled", True):
        return "realtime off: normal policy"
    if not may_raise_priority():
        return "no CAP_SYS_NICE: normal policy (a raised nice level could not be taken back at the go)"
    os.setpriority(os.PRIO_PROCESS, 0, STANDBY_NICE)
    return f"nice {STANDBY_NICE} until the go"


def raise_process(pid: int, policy: str, priority: int, nice: int) -> bool:
    """The supervisor, promoting a standby: its threads to the service's policy at once, so that the
    standby reads its go and sets itself up at its priority (it then applies its settings itself, with
    their report). Only a rig.supervise.runner process, only where permitted; False otherwise."""
    try:
        if b"rig.supervise.runner" not in Path(f"/proc/{pid}/cmdline").read_bytes():
            return False  # a command prefix in between (sudo, ssh): the standby does it alone
        for tid in thread_ids(pid):
            with contextlib.suppress(ProcessLookupError):
                if policy in ("fifo", "rr"):
                    os.sched_setscheduler(tid, POLICIES[policy], os.sched_param(priority))
                else:
                    os.setpriority(os.PRIO_PROCESS, tid, nice)
        return True
    except (OSError, ValueError):
        return False


def supervisor_policy(priority: int) -> str:
    """The supervisor in real time: SCHED_FIFO at `priority` on its threads (the exit watch, the
    promotion of standbys and the Zenoh router beat CPU hogs), with SCHED_RESET_ON_FORK on the
    calling (main) thread so that the processes it starts begin at the normal policy. Threads the
    main thread starts later begin at the normal policy too: they call thread_policy(). "" or the
    reason it was not applied."""
    if priority <= 0:
        return "realtime.supervisor_priority = 0: normal policy"
    try:
        _each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority)))
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except PermissionError as exc:
        return f"SCHED_FIFO not permitted ({_errname(exc)}): normal policy"
    return ""


def thread_policy(priority: int) -> None:
    """The calling thread to SCHED_FIFO at `priority` where permitted (see supervisor_policy)."""
    if priority > 0:
        with contextlib.suppress(PermissionError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def normal_policy() -> None:
    """Every thread back to the normal policy (the supervisor's summary after a run: seconds of CPU)."""
    with contextlib.suppress(PermissionError):
        _each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0)))


def _rlimit(name: str) -> str:
    soft = resource.getrlimit(getattr(resource, name))[0]
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)


RUNAWAY_GRACE_S = 1.0  # (s) SIGKILL this long after SIGXCPU, for a process that does not end at it


def rt_throttling() -> str:
    """The kernel's real-time throttling, for the log: what bounds a runaway thread besides runaway_guard."""
    try:
        runtime = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
        period = int(Path("/proc/sys/kernel/sched_rt_period_us").read_text())
    except (OSError, ValueError):
        return "unknown"
    if runtime < 0 or runtime >= period:
        return f"off (sched_rt_runtime_us {runtime} of {period}): real-time threads may take every CPU"
    return f"on: {100 * (period - runtime) / period:.0f} % of each CPU kept for the normal policy"


def runaway_guard(seconds: float) -> dict[str, Any]:
    """RLIMIT_RTTIME at `seconds`: a thread of this process at a real-time policy that runs that long on
    the CPU without sleeping (a loop that never blocks, a C call stuck holding the interpreter lock)
    gets SIGXCPU. faulthandler writes every thread's traceback to stderr (the service's log), then the
    signal's default action ends the process and the supervisor restarts the service; SIGKILL follows
    RUNAWAY_GRACE_S later. Without it, on a kernel whose real-time throttling is off, such a thread
    holds its CPU for good, and the normal policy (the ground station, adapters, a shell) with it.
    Any sleep (a condition wait, a blocking read) resets the count; preemption does not."""
    if seconds <= 0:
        return {"applied": False, "seconds": 0.0, "error": "realtime.runaway_s = 0: no limit"}
    soft = int(seconds * 1e6)
    hard = soft + int(RUNAWAY_GRACE_S * 1e6)
    try:
        resource.setrlimit(resource.RLIMIT_RTTIME, (soft, hard))
    except (OSError, ValueError) as exc:  # a hard limit below ours, set by whoever started us
        return {"applied": False, "seconds": seconds, "error": f"RLIMIT_RTTIME refused: {exc}"}
    faulthandler.register(signal.SIGXCPU, file=sys.stderr, all_threads=True, chain=True)
    return {"applied": True, "seconds": seconds, "error": "", "rlimit_rttime_us": [soft, hard]}


class RunawayWatch:
    """The other half of the runaway guard: a callback of the node's executor that has used `seconds` of
    CPU (a Python loop that never returns). RLIMIT_RTTIME does not see it when other threads of the
    process keep asking for the interpreter lock (Zenoh's, delivering inputs): the looping thread then
    waits at every hand-off, and each wait is a sleep. This watch, a thread of its own, looks at the
    callback that runs (Node.callback_busy: since when, on which thread) every quarter second and reads
    that thread's CPU clock; past `seconds` of CPU in one callback it ends the process as RLIMIT_RTTIME
    does: SIGXCPU, every thread's traceback in the log (faulthandler). A callback that waits uses no CPU
    and is left alone. A native call that holds the lock keeps this thread out too: that one is
    RLIMIT_RTTIME's."""

    def __init__(self, busy: Any, seconds: float) -> None:
        self.busy = busy  # () -> (since ns, thread ident); since = 0 while no callback runs
        self.limit_ns = int(seconds * 1e9)
        self._seen = (0, 0)
        self._cpu0 = 0

    def look(self) -> int:
        """CPU (ns) that the running callback has used since this watch first saw it; 0 without one."""
        since, ident = self.busy()
        if not since:
            self._seen = (0, 0)
            return 0
        try:
            cpu = time.clock_gettime_ns(time.pthread_getcpuclockid(ident))
        except (OSError, ValueError, OverflowError):  # the thread ended in between
            return 0
        if (since, ident) != self._seen:
            self._seen, self._cpu0 = (since, ident), cpu
            return 0
        return cpu - self._cpu0

    def start(self, stop: Any) -> threading.Thread:
        def watch() -> None:
            period = min(0.25, self.limit_ns / 4e9)
            while not stop.wait(period):
                used = self.look()
                if used >= self.limit_ns:
                    log.error("realtime: runaway: a callback has used %.1f s of CPU (realtime.runaway_s %.1f s): "
                              "ending the process", used / 1e9, self.limit_ns / 1e9)
                    os.kill(os.getpid(), signal.SIGXCPU)
                    return

        t = threading.Thread(target=watch, daemon=True, name="runaway-watch")
        t.start()
        return t


def set_affinity(text: str) -> dict[str, Any]:
    cpus = parse_cpus(text)
    out: dict[str, Any] = {"requested": text or "all", "error": ""}
    if cpus:
        try:
            _each_thread(lambda tid: os.sched_setaffinity(tid, cpus))
        except OSError as exc:  # EINVAL: none of these CPUs exists (or is allowed here)
            out["error"] = f"affinity {text!r} refused ({_errname(exc)}): every CPU kept"
    out["applied"] = sorted(os.sched_getaffinity(0))
    return out


def lock_memory() -> dict[str, Any]:
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        # VmLck counts reserved address space too; VmRSS is what the lock made resident
        return {"applied": True, "error": "", "locked_kb": _status_kb("VmLck"), "resident_kb": _status_kb("VmRSS")}
    err = ctypes.get_errno()
    return {"applied": False, "locked_kb": _status_kb("VmLck"),
            "error": f"mlockall refused ({errno.errorcode.get(err, err)}: no CAP_IPC_LOCK, RLIMIT_MEMLOCK "
                     f"{_rlimit('RLIMIT_MEMLOCK')} B, resident {_status_kb('VmRSS')} kB)"}


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


class IdleCollector:
    """gc = idle: the garbage collector off the hot path. After start-up everything alive is frozen
    (gc.freeze: never scanned again), the automatic threshold is raised to `threshold` (a backstop),
    and the node's executor calls this object when it has `idle_s` or more before its next action:
    it collects the young generations (an older one as Python would, every OLD_EVERY collections)."""

    def __init__(self, threshold: int, idle_ms: float) -> None:
        gc.collect()
        gc.freeze()
        self.frozen = gc.get_freeze_count()
        self.threshold = threshold
        _, t1, t2 = gc.get_threshold()
        gc.set_threshold(threshold, t1, t2)
        self.idle_s = idle_ms / 1e3
        self.collections = [0, 0, 0]
        self.max_us = [0.0, 0.0, 0.0]

    def __call__(self, slack_s: float) -> bool:
        """Collect if there is garbage to look at and time to do it; True when it collected."""
        if slack_s < self.idle_s:
            return False
        c0, c1, c2 = gc.get_count()
        if c0 < YOUNG_MIN:
            return False
        gen = 2 if c2 >= OLD_EVERY and c1 >= OLD_EVERY else 1 if c1 >= OLD_EVERY else 0
        t0 = time.perf_counter()
        gc.collect(gen)
        us = (time.perf_counter() - t0) * 1e6
        self.collections[gen] += 1
        self.max_us[gen] = max(self.max_us[gen], us)
        return True

    def report(self) -> dict[str, Any]:
        return {"mode": "idle", "frozen_objects": self.frozen, "threshold": self.threshold,
                "idle_ms": self.idle_s * 1e3, "idle_collections": list(self.collections),
                "idle_max_us": [round(x, 1) for x in self.max_us], "automatic_collections":
                [s["collections"] for s in gc.get_stats()]}


class Applied:
    """What apply() did, for the log and for rig/param/<service> (live figures such as the collector's)."""

    def __init__(self, report: dict[str, Any], rt: dict[str, Any], sc: dict[str, Any] | None = None) -> None:
        self.static = report
        self.rt = rt
        self.sc = sc or {}
        self.collector: IdleCollector | None = None

    def schedule(self) -> None:
        """services.<service>.sched, priority, nice on every thread of the process (see set_policy)."""
        if not self.static.get("enabled"):
            return
        sc = self.sc
        s = self.static["sched"] = set_policy(str(sc.get("sched", "other")), int(sc.get("priority", 1)),
                                              int(sc.get("nice", 0)))
        log.info("realtime: sched %s%s on %d threads (%s)", s["applied"],
                 f" {s['priority']}" if s["applied"] != "other" else f" nice {s['nice']}", s["threads"],
                 sched_summary())
        if s["fallback"]:
            log.warning("realtime fallback: %s", s["fallback"])

    def pre_freeze(self) -> None:
        """A standby: freeze what its imports left (the go then collects only what the setup made)."""
        if self.static.get("enabled") and self.rt.get("gc", "idle") == "idle":
            gc.collect()
            gc.freeze()

    def keep_gc_off_the_hot_path(self) -> IdleCollector | None:
        """realtime.gc = idle, once the service's start-up objects exist (after its setup)."""
        if self.static.get("enabled") and self.rt.get("gc", "idle") == "idle":
            self.collector = IdleCollector(int(self.rt.get("gc_threshold", 20000)),
                                           float(self.rt.get("gc_idle_ms", 2.0)))
            c = self.collector.report()
            log.info("realtime: gc idle (froze %d objects, automatic threshold %d, idle collections from %g ms "
                     "of slack)", c["frozen_objects"], c["threshold"], c["idle_ms"])
        elif self.static.get("enabled"):
            log.info("realtime: gc default (threshold %s)", gc.get_threshold())
        return self.collector

    def guard_runaway(self) -> None:
        """realtime.runaway_s (runaway_guard), once the service is set up: its imports and its setup
        (a texture built at start) may run longer without sleeping. Only at a real-time policy."""
        if not self.static.get("enabled"):
            return
        applied = (self.static.get("sched") or {}).get("applied", "other")
        if applied not in ("fifo", "rr"):
            self.static["runaway"] = {"applied": False, "seconds": 0.0,
                                      "error": f"sched {applied}: the normal policy needs no limit"}
            return
        r = self.static["runaway"] = runaway_guard(float(self.rt.get("runaway_s", 5.0)))
        if r["applied"]:
            log.info("realtime: runaway guard: a thread that runs %g s without sleeping, or a callback that uses "
                     "as much CPU, ends the process (SIGXCPU: every thread's traceback in this log; SIGKILL %g s "
                     "later); kernel throttling %s",
                     r["seconds"], RUNAWAY_GRACE_S, rt_throttling())
        elif r["seconds"]:
            log.warning("realtime fallback: %s", r["error"])

    def report(self) -> dict[str, Any]:
        out = dict(self.static)
        if self.collector is not None:
            out["gc"] = self.collector.report()
        elif self.static.get("enabled"):
            out["gc"] = {"mode": "default", "threshold": list(gc.get_threshold())}
        out["threads_now"] = sched_summary()
        out["pid"] = os.getpid()
        return out


def prepare(service: str, cfg: dict[str, Any]) -> Applied:
    """CPU affinity and the memory lock of services.<service>, in real time: at the start of a service,
    or in a standby once it has imported everything and opened its session (neither changes what the
    rest of the rig gets of the CPUs). Then Applied.schedule() for the policy."""
    rt = cfg.get("realtime") or {}
    if not rt.get("enabled", True):
        log.info("realtime: off (realtime.enabled = false): %s", sched_summary())
        return Applied({"enabled": False}, rt)
    sc = cfg["services"][service]
    report: dict[str, Any] = {"enabled": True}
    report["cpus"] = set_affinity(str(sc.get("cpus", "")))
    report["mlockall"] = lock_memory() if sc.get("mlockall") else {"applied": False, "error": "not requested"}
    c, mem = report["cpus"], report["mlockall"]
    log.info("realtime: cpus %s, mlockall %s", ",".join(map(str, c["applied"])),
             f"on ({mem['resident_kb'] // 1024} MB resident)" if mem["applied"] else "off")
    for problem in (c["error"], mem["error"] if sc.get("mlockall") else ""):
        if problem:
            log.warning("realtime fallback: %s", problem)
    return Applied(report, rt, sc)


def apply(service: str, cfg: dict[str, Any]) -> Applied:
    """prepare() and schedule() at once: the start of a service, before its imports and its Zenoh
    session (whose threads inherit the policy)."""
    applied = prepare(service, cfg)
    applied.schedule()
    return applied
