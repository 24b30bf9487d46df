"""The supervisor behind `rig up`: one config in, a whole rig running, a recording out.

It listens on zenoh.endpoint, starts each service as its own OS process (or all in one process
with --in-process), waits for their liveliness tokens, drives the lockstep clock or lets the
real-time rig run, watches every OS process and its liveliness token, restarts by policy,
and stops everything in order (controller first, recorder last) with SIGTERM, then SIGKILL
after run.stop_timeout.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocol import codec
from protocol import messages as m
from protocol.stamps import to_ns, to_time
from protocol.topics import ALIVE, COMMAND_RESULT, EVENTS, GROUND_COMMAND, READY, RECORDER_FLUSH, STANDBY
from rig.config import dumps
from rig.runtime import clock, wire
from rig.runtime.gc_batch import batched_collection, run_threshold
from rig.runtime.lockstep import LockstepError, Master, ZenohStepper
from rig.services import SUPERVISOR, interface, interfaces, lockstep_order, needed, stop_order
from rig.supervise import event_sender, forked, inprocess, process_identity, standbys

log = logging.getLogger("rig.supervisor")
WALL_STEP_NS = 100_000_000  # a wall clock that moves this far against the rig clock is reported (clock.wall_step)

# The stop order (the controller first: no more commands; the recorder last: it records the rest) and
# the standby order (one at a time, the control chain's first) come from the services' declarations.


def exit_text(code: int | None) -> str:
    """A process's exit status for events and errors: the signal's name for a negative code."""
    if code is None or code >= 0:
        return f"code {code}"
    try:
        name = signal.Signals(-code).name
    except ValueError:
        name = f"signal {-code}"
    if -code == signal.SIGXCPU:
        return (f"code {code} ({name}: at a real-time policy, a thread ran realtime.runaway_s without sleeping "
                "or a callback used that much CPU; the tracebacks are in the log)")
    return f"code {code} ({name})"


class RunFailed(RuntimeError):
    pass


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes] | forked.ForkedProcess
    log_path: Path
    restarts: int = 0
    started: float = field(default_factory=time.monotonic)
    standby: bool = False  # a pre-started process waiting for its go (rig.supervise.runner --standby)
    up: bool = False  # real time: its liveliness token has come since its start (the supervisor judges it by it)


class Supervisor:
    def __init__(self, cfg: dict[str, Any], out: Path, *, in_process: bool = False) -> None:
        self.cfg = cfg
        self.out = out
        self.in_process = in_process
        self.stop = threading.Event()
        self.procs: dict[str, Proc] = {}
        self.failed: list[str] = []
        self.events_seq = 0
        self.bus: Any = None
        self._sender: event_sender.Sender | None = None  # real time: the supervisor's puts (rig.supervise.event_sender)
        self.stop_reason = ""
        self._stops_ignored: set[str] = set()  # real time: publishers whose stop request was ignored
        self.result: Any = None
        self.summary: dict[str, Any] | None = None  # set only when summary.json could not be written
        self._pids_unwritten = False
        self.participants = lockstep_order(cfg)
        rank = {n: i for i, n in enumerate(self.participants)}
        self.services = sorted((n for n in cfg["services"] if needed(cfg, n)),
                               key=lambda n: (interface(n).start_stage, rank.get(n, -1)))
        self.lockstep = cfg["run"]["clock"] == "lockstep"
        self._alive: set[str] = set()
        # When each name's token last came (monotonic): a process whose token came after its start is
        # up, and judged by it from then on. (Zenoh reports a key's first token and its last one's end:
        # a new process whose token overlaps its predecessor's brings no put.)
        self._alive_put: dict[str, float] = {}
        self._answered: set[tuple[str, int]] = set()
        self._alive_cv = threading.Condition()
        # Real time: a standby per service (services.NAME.standby), promoted at a restart.
        self.standbys: dict[str, Proc] = {}
        self._standby_ready: set[str] = set()
        self._standby_failures: dict[str, int] = {}
        self._rt_priority = 0  # real time: the supervisor's SCHED_FIFO priority (realtime.supervisor_priority)
        # Topics a caller reads back after the run: read with the summary's, in one pass, into messages.
        self.read_back: tuple[str, ...] = ()
        self.messages: dict[str, list[Any]] = {}
        # The recorder's recorder.stopped event, if it sent one (rig.record.recorder: a full disk, a failed write).
        self.recorder_stopped: dict[str, Any] | None = None

    # ------------------------------------------------------------------ events
    def event(self, code: str, text: str, level: int = 20, t_ns: int | None = None, **data: Any) -> None:
        log.log(level, "%s: %s", code, text)
        if self.bus is None:
            return
        self.events_seq += 1
        stamp = t_ns if t_ns is not None else (0 if self.lockstep else clock.now_ns())
        ev = m.Event(header=m.Header(stamp=to_time(stamp)), source="supervisor", level=level, code=code,
                     text=text, data=[m.KeyValue(key=k, value=str(v)) for k, v in data.items()])
        out = self._sender or self.bus
        out.put(EVENTS, codec.encode(ev), wire.attach(SUPERVISOR, EVENTS, self.events_seq, stamp))

    # ------------------------------------------------------------------ processes
    def _spawn(self, name: str, *, standby: bool = False) -> Proc:
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        fh = open(log_path, "ab")  # noqa: SIM115 - owned by the child
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        # services.NAME.command: a prefix such as `ip netns exec NS` (another network namespace).
        prefix = [str(a) for a in self.cfg["services"].get(name, {}).get("command", [])]
        popen = subprocess.Popen(
            [*prefix, sys.executable, "-m", "rig.supervise.runner", name, str(self.out / "config.resolved.json"),
             *(["--standby"] if standby else [])],
            stdin=subprocess.PIPE if standby else None, stdout=fh, stderr=subprocess.STDOUT, env=env,
            start_new_session=True)
        fh.close()
        proc = Proc(name, popen, log_path, standby=standby)
        if standby:
            self.standbys[name] = proc
        else:
            self.procs[name] = proc
        self._write_pids()
        # Woken at the exit of the process (waitpid in a thread of its own), not at the next poll.
        threading.Thread(target=self._watch_exit, args=(popen,), daemon=True, name=f"wait-{name}").start()
        return proc

    def _watch_exit(self, popen: subprocess.Popen[bytes] | forked.ForkedProcess) -> None:
        if self._rt_priority:
            from rig.runtime import realtime

            realtime.thread_policy(self._rt_priority)
        popen.wait()
        with self._alive_cv:
            self._alive_cv.notify_all()

    def _fork_all(self) -> None:
        """Lockstep: fork every service without a command prefix (rig.supervise.forked), before the
        supervisor's Zenoh session and its first thread; the rest are spawned as in real time."""
        why = forked.why_not()
        if not why:
            forked.preload()
            why = forked.why_not()  # an import that starts a thread rules the fork out too
        if why:
            log.info("services spawned, not forked: %s", why)
            return
        logs = self.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        started = []
        for name in self.services:
            if self.cfg["services"].get(name, {}).get("command"):
                continue
            proc = forked.fork_service(name, self.out / "config.resolved.json", logs / f"{name}.log")
            self.procs[name] = Proc(name, proc, logs / f"{name}.log")
            started.append(proc)
        for proc in started:  # the threads once every fork is done
            proc.start_reaper()
            threading.Thread(target=self._watch_exit, args=(proc,), daemon=True, name=f"wait-{proc.pid}").start()
        self._write_pids()

    def _write_pids(self) -> None:
        pids = {name: p.popen.pid for name, p in self.procs.items()}
        standby = {name: p.popen.pid for name, p in self.standbys.items()}
        # Written aside and renamed: tests and tools read it while the supervisor rewrites it.
        path = self.out / "processes.json"
        tmp = path.with_name(path.name + ".tmp")
        try:
            tmp.write_text(json.dumps({"supervisor": os.getpid(), "services": pids, "standby": standby}))
            os.replace(tmp, path)
        except OSError as exc:  # a full disk: a list for tools, not worth a restart that does not happen
            if not self._pids_unwritten:
                log.warning("could not write %s (%s): it lists the pids of an earlier moment", path, exc)
            self._pids_unwritten = True

    def _on_recorder_event(self, key: str, payload: bytes, att: bytes | None) -> None:
        """The recorder's own `recorder.stopped` event: the summary's word for a recording whose file could
        not be finished (a write that failed), which the file itself cannot give."""
        gid, meta = wire.publisher_id(att), wire.unpack(att, key)
        if gid is None or gid[:3] != wire.RIG_GID or meta is None or meta.src != "recorder":
            return  # (the recorder's own publication only: anyone on the network can put an event)
        if self.recorder_stopped is not None:
            return
        try:
            ev = codec.decode(m.Event, payload)
        except codec.DecodeError:
            return
        if ev.code == "recorder.stopped" and ev.source == "recorder":
            data = {kv.key: kv.value for kv in ev.data}
            self.recorder_stopped = {"stamp_ns": to_ns(ev.header.stamp), "reason": data.get("reason", ev.text),
                                     "file_finished": data.get("file_finished") == "True"}

    def _on_standby(self, sample_key: str, put: bool) -> None:
        self._on_token(self._standby_ready, sample_key, put)

    def _on_alive(self, sample_key: str, put: bool) -> None:
        if put:
            self._alive_put[sample_key.rsplit("/", 1)[-1]] = time.monotonic()
        self._on_token(self._alive, sample_key, put)

    def _on_token(self, names: set[str], sample_key: str, put: bool) -> None:
        """A liveliness token .../NAME came (put) or went: `names` follows it."""
        name = sample_key.rsplit("/", 1)[-1]
        with self._alive_cv:
            if put:
                names.add(name)
            else:
                names.discard(name)
            self._alive_cv.notify_all()

    def _wait_alive(self, names: list[str], timeout: float, deadline: float) -> None:
        """Until every one of `names` has its liveliness token; RunFailed at `deadline` (monotonic),
        the end of run.startup_timeout = `timeout`, or when one exits."""
        with self._alive_cv:
            while True:
                missing = [n for n in names if n not in self._alive]
                if not missing:
                    return
                for n in missing:
                    p = self.procs.get(n)
                    if p is not None and p.popen.poll() is not None:
                        raise RunFailed(f"{n} exited with code {p.popen.returncode} at start-up; "
                                        f"see {p.log_path}:\n{_tail(p.log_path)}")
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RunFailed(f"services not up after {timeout} s: {', '.join(missing)}")
                self._alive_cv.wait(min(left, 0.05))

    def dead_participant(self, released: frozenset[str] = frozenset()) -> str | None:
        """The first lockstep participant whose process has ended (None while all run), of those not
        released (done: they acknowledged their stop step)."""
        for name in self.participants:
            if name in released:
                continue
            p = self.procs.get(name)
            if p is not None and p.popen.poll() is not None:
                return name
        return None

    # ------------------------------------------------------------------ run
    def run(self) -> int:
        if not self.lockstep:  # as in every service
            sys.setswitchinterval(float(self.cfg["run"]["switch_interval_ms"]) / 1e3)
        self.out.mkdir(parents=True, exist_ok=True)
        # The run owns its folder: outputs of an earlier run there would be mistaken for this one's.
        for stale in [*self.out.glob("rig*.mcap"), self.out / "summary.json", self.out / "metadata.yaml",
                      self.out / "ground.rrd", self.out / "processes.json", *self.out.glob("logs/*.log")]:
            stale.unlink(missing_ok=True)
        self.cfg["run"]["out"] = str(self.out)
        self.cfg["run"]["epoch_ns"] = 0 if self.lockstep else clock.now_ns()
        # Real time: every process of the rig on this host keeps one clock (rig.runtime.clock); a
        # config carried over from a recording never brings its own.
        self.cfg["run"]["clock_offset_ns"] = 0 if self.lockstep else clock.offset_ns()
        self.cfg["run"]["clock_boot_id"] = "" if self.lockstep else clock.boot_id()
        self.cfg["run"]["supervisor"] = process_identity.identity(os.getpid())
        (self.out / "config.resolved.json").write_text(dumps(self.cfg))
        with batched_collection(run_threshold(self.cfg)):
            return self._run_and_summarize()

    def _run_and_summarize(self) -> int:
        try:
            if self.in_process:
                inprocess.run_in_process(self)
            else:
                self._run_processes()
        except (RunFailed, LockstepError) as exc:
            log.error("run failed: %s", exc)
            self.failed.append(str(exc))
        code = 1 if self.failed else 0
        summary_path = self.out / "summary.json"
        try:
            from rig.record.summary import SUMMARY_TOPICS, summarize

            mcap = self.out / "rig.mcap"
            if mcap.exists() and self.read_back and not self.messages:  # one pass for the summary and the caller
                from rig.record.analysis import messages_of

                self.messages = messages_of(mcap, {*SUMMARY_TOPICS, *self.read_back})
            summary = summarize(mcap, self.cfg, self.messages or None)
            stopped = self.recorder_stopped
            if stopped is not None and (summary.get("recording") or {}).get("complete") is not False:
                # A write failed: the file has no summary section to say so (its complete chunks: rig mcap recover).
                summary["recording"] = {
                    "complete": False, "stopped_s": stopped["stamp_ns"] / 1e9 - self.cfg["run"]["epoch_ns"] / 1e9,
                    "reason": stopped["reason"], "source": "the recorder's recorder.stopped event",
                    "file_finished": stopped["file_finished"]}
        except Exception as exc:  # a broken recording must still leave a summary saying so
            log.exception("summary failed")
            summary = {"error": f"summary failed: {exc}"}
            code = code or 1
        summary["run"] = {"ok": not self.failed, "errors": self.failed, "stop_reason": self.stop_reason,
                          "clock": self.cfg["run"]["clock"], "seed": self.cfg["run"]["seed"],
                          "in_process": self.in_process, "out": str(self.out)}
        if self.result is not None:
            summary["run"].update({"sim_end_s": self.result.end_ns / 1e9, "steps": self.result.steps,
                                   "wall_s": self.result.wall_s,
                                   "real_time_factor": (self.result.end_ns / 1e9) / max(self.result.wall_s, 1e-9)})
        try:
            summary_path.write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
        except OSError as exc:  # a full disk: say so, and give the summary on the console instead
            summary_path.unlink(missing_ok=True)  # (not an empty or half-written one)
            summary["run"]["ok"] = False
            summary["run"]["errors"].append(f"could not write {summary_path}: {exc}")
            log.error("could not write %s (%s): the summary follows\n%s", summary_path, exc,
                      json.dumps(summary, indent=2, sort_keys=True, default=str))
            self.summary = summary
            return code or 1
        from rig.record import rosbag2_metadata

        # Again here: a killed recorder wrote none, a restarted one listed only what it saw at its close.
        # (Not when the recorder wrote it after every recording's last change: the same file again.)
        meta = self.out / rosbag2_metadata.FILENAME
        done = meta.stat().st_mtime_ns if meta.exists() else -1
        if any(p.stat().st_mtime_ns >= done for p in rosbag2_metadata.recordings(self.out)) or done < 0:
            rosbag2_metadata.write_quietly(self.out)
        return code

    def _run_processes(self) -> None:
        from rig.runtime.transport import ZenohBus, ros2_domain, zenoh_config

        if self.lockstep and self.cfg["run"]["fork_start"]:
            self._fork_all()
        listen = bool(self.cfg["zenoh"]["listen"])
        zconf = zenoh_config(self.cfg, listen=listen)
        if listen and not self.cfg["zenoh"]["config"]:
            # A router with multicast scouting off (zenoh_config) has nobody to scout: Zenoh's default
            # wait for scouting results at open (scouting/delay, 500 ms) would be dead time.
            zconf.insert_json5("scouting/delay", "0")
        self.bus = ZenohBus(zconf, domain=ros2_domain(self.cfg))
        self.bus.subscribe(EVENTS, self._on_recorder_event)
        if not self.lockstep:  # (lockstep: nothing is forwarded while the supervisor puts)
            self._sender = event_sender.Sender(self.bus)
        rt = self.cfg.get("realtime") or {}
        if not self.lockstep and rt.get("enabled", True):
            from rig.runtime import realtime

            self._rt_priority = int(rt.get("supervisor_priority", 0))
            why = realtime.supervisor_policy(self._rt_priority)
            if why:
                self._rt_priority = 0
                log.warning("realtime fallback: supervisor: %s", why)
            else:
                log.info("realtime: supervisor sched fifo %d (%s)", self._rt_priority, realtime.sched_summary())
            log.info("realtime: kernel real-time throttling %s", realtime.rt_throttling())
        try:
            self.bus.session.liveliness().declare_subscriber(
                ALIVE + "*", lambda s: self._on_alive(str(s.key_expr), s.kind == _PUT), history=True)
            self.bus.session.liveliness().declare_subscriber(
                STANDBY + "*", lambda s: self._on_standby(str(s.key_expr), s.kind == _PUT), history=True)
            timeout = float(self.cfg["run"]["startup_timeout"])
            deadline = time.monotonic() + timeout
            for stage in self._start_stages():
                for name in stage:
                    if name not in self.procs:  # (forked)
                        self._spawn(name)
                self._wait_alive(list(self.procs), timeout, deadline)
            self.event("rig.up", f"services up: {', '.join(self.services)}")
            self.bus.liveliness_token(READY)  # tools and tests wait for this
            if self.lockstep:
                stepper = ZenohStepper(self.bus, float(self.cfg["lockstep"]["ack_timeout"]),
                                       dead=self.dead_participant)
                master = Master(self.cfg, self.participants, stepper, self.bus)
                watcher = threading.Thread(target=self._watch_lockstep, daemon=True)
                watcher.start()
                self._trace_steps(stepper)
                self.result = master.run(float(self.cfg["run"]["duration"]), stop=self.stop)
                self.stop_reason = self.result.stop_reason
                self._write_step_profile(stepper)
                self._flush_recorder(self.result.watermarks)
            else:
                self._run_realtime()
        finally:
            if self._sender is not None:  # its events reach the recorder before the recorder stops
                if not self._sender.close(float(self.cfg["run"]["stop_timeout"])):
                    log.warning("%d events not sent at the stop", self._sender.backlog())
                self._sender = None
            self._stop_all()
            self.bus.close()
            if self._rt_priority:
                from rig.runtime import realtime

                realtime.normal_policy()  # the summary next: seconds of CPU

    def _trace_steps(self, stepper: Any) -> None:
        if self.cfg["lockstep"]["trace"]:
            stepper.trace = []

    def _write_step_profile(self, stepper: Any) -> None:
        if stepper.trace is None or self.result is None:
            return
        from rig.runtime import lockstep_profile

        result = lockstep_profile.write(self.out, stepper.trace, self.result.wall_s)
        log.info("lockstep profile (median us / sum ms per phase), %s:\n%s",
                 self.out / "lockstep_profile.json", lockstep_profile.table(result))

    def _start_stages(self) -> list[list[str]]:
        """Real time: in the declared start stages (the recorder first, the controller last, the rest in
        between), each stage once the previous one's tokens are up. A service's token is declared after
        its subscriptions, so the recording holds every stream from its first message, and the flight (the controller's
        autostart) begins once the rig is up rather than while a slow service (the ground station,
        seconds on a loaded machine) still starts. Lockstep: all at once (nothing moves before the
        master's first step, and the recorder's flush checks that it got everything)."""
        if self.lockstep:
            return [list(self.services)]
        stages: dict[int, list[str]] = {}
        for name in self.services:
            stages.setdefault(interface(name).start_stage, []).append(name)
        return [stages[k] for k in sorted(stages)]

    def _watch_lockstep(self) -> None:
        # Lockstep cannot restart a service without losing determinism: a death fails the run.
        while not self.stop.is_set():
            for name, p in list(self.procs.items()):
                if p.popen.poll() is not None and name not in self.participants:
                    self._handle_exit(p)
            time.sleep(0.05)

    def _run_realtime(self) -> None:
        stop_requested = threading.Event()

        def on_event(key: str, payload: bytes, att: bytes | None) -> None:
            try:
                ev = codec.decode(m.Event, payload)
            except codec.DecodeError:
                return
            if ev.code != "run.stop_requested":
                return
            gid = wire.publisher_id(att)
            if gid is None or gid[:3] != wire.RIG_GID:
                self._ignore_stop(ev, gid)
                return
            self.stop_reason = ev.text or f"{ev.source} requested stop"
            stop_requested.set()

        self.bus.subscribe(EVENTS, on_event)
        self.bus.subscribe(GROUND_COMMAND, self._on_link_command)
        deadline = time.monotonic() + float(self.cfg["run"]["duration"])
        lost: dict[str, float] = {}
        grace = float(self.cfg["run"]["liveliness_grace"])
        settle = (int(self.cfg["zenoh"]["lease_ms"]) or 10_000) / 1e3 + 1.0  # (0: Zenoh's default lease, 10 s)
        watch = self._start_topic_watch()
        departure = clock.wall_departure_ns()
        while not self.stop.is_set() and not stop_requested.is_set():
            now = time.monotonic()
            departure = self._report_wall_step(departure)
            if now >= deadline:
                self.stop_reason = "duration"
                break
            if watch is not None and watch.due(now) and self._topics_missing(watch):
                break
            standbys.keep_standbys(self)
            for p in list(self.procs.values()):
                if p.popen.poll() is not None:
                    lost.pop(p.name, None)
                    self._handle_exit(p)
                    continue
                # A live process whose liveliness token vanished is hung (or cut off): kill it so
                # that the restart policy applies. Judged once its token has come (a put after its
                # start, or a token there one lease after its start: a dead predecessor's is gone by
                # then), else once run.startup_timeout after its start has passed.
                if not p.up and (self._alive_put.get(p.name, -math.inf) >= p.started
                                 or (p.name in self._alive and now - p.started > settle)):
                    p.up = True
                if p.name not in self._alive and (p.up or now - p.started > float(self.cfg["run"]["startup_timeout"])):
                    since = lost.setdefault(p.name, now)
                    if now - since > grace:
                        self.event("service.unresponsive", f"{p.name} lost its liveliness token for "
                                   f"{now - since:.1f} s while its process runs: killing it", level=30,
                                   service=p.name)
                        p.popen.kill()
                        lost.pop(p.name, None)
                elif p.name in self._alive:
                    lost.pop(p.name, None)
            with self._alive_cv:
                self._alive_cv.wait(0.02)
        if self.stop.is_set():
            self.stop_reason = "interrupted"

    def _ignore_stop(self, ev: m.Event, gid: bytes | None) -> None:
        """A stop request that no rig node sent (a foreign ROS 2 node, a bare Zenoh put): the run goes on.
        Reported once per publisher."""
        who = "a publisher without the rmw_zenoh attachment" if gid is None else f"foreign publisher {gid.hex()}"
        if who in self._stops_ignored or len(self._stops_ignored) >= 16:
            return
        self._stops_ignored.add(who)
        self.event("run.stop_ignored", f"stop request from {who} (source {ev.source!r}) ignored: only a rig "
                   "node stops the run; stop it with SIGINT or SIGTERM to `rig up`", level=30,
                   source=ev.source)

    def _report_wall_step(self, reported: int) -> int:
        """Report a step of the wall clock (the rig clock does not follow it); the departure now."""
        departure = clock.wall_departure_ns()
        step = departure - reported
        if abs(step) < WALL_STEP_NS:
            return reported
        where = ("agrees with the wall clock again" if abs(departure) < WALL_STEP_NS else
                 f"is now {departure / 1e9:+.3f} s from the wall clock, and so are its stamps from those of "
                 "publishers that read the wall clock (a ROS 2 node, another host) until the rig restarts")
        self.event("clock.wall_step", f"the wall clock stepped by {step / 1e9:+.3f} s; the rig clock does not step "
                   f"(timers, stamps and the recording go on) and {where}", level=30,
                   step_s=f"{step / 1e9:.6f}", departure_s=f"{departure / 1e9:.6f}")
        return departure

    def _start_topic_watch(self) -> Any:
        """Real time: watch that every stream the running services consume gets a publisher."""
        if self.cfg["run"]["missing_topics"] == "off":
            return None
        from rig.supervise.topic_watch import start_watch

        return start_watch(self.bus.session, list(self.procs), float(self.cfg["run"]["startup_timeout"]),
                           self.bus.keys.domain)

    def _topics_missing(self, watch: Any) -> bool:
        """Report the consumed topics that stayed silent; True when that fails the run."""
        text = watch.report(float(self.cfg["run"]["startup_timeout"]), tuple(self.procs))
        if not text:
            return False
        fail = self.cfg["run"]["missing_topics"] == "fail"
        self.event("topic.missing", text, level=40 if fail else 30, topics=",".join(watch.missing()))
        if fail:
            self.failed.append(text)
            self.stop_reason = "missing topic"
        return fail

    def _on_link_command(self, key: str, payload: bytes, att: bytes | None) -> None:
        """Real time: the nodes apply link changes themselves; the supervisor validates and answers."""
        try:
            cmd = codec.decode(m.GroundCommand, payload)
        except codec.DecodeError:
            return
        if cmd.command != "link" or (cmd.source, cmd.id) in self._answered:
            return
        self._answered.add((cmd.source, cmd.id))
        from rig.runtime.links import parse_link_command

        try:
            lc = parse_link_command(cmd.args)
            ok, text = True, f"link {lc.topic} ({lc.subscriber}): {lc.changes}"
        except ValueError as exc:
            ok, text = False, f"link refused: {exc}"
        self.events_seq += 1
        now = clock.now_ns()
        res = m.CommandResult(header=m.Header(stamp=to_time(now)), id=cmd.id, source="supervisor", accepted=ok,
                              message=text)
        out = self._sender or self.bus
        out.put(COMMAND_RESULT, codec.encode(res), wire.attach(SUPERVISOR, COMMAND_RESULT, self.events_seq, now))
        self.event("link.changed" if ok else "command.refused", text, level=20 if ok else 30)

    def _handle_exit(self, p: Proc) -> None:
        policy = self.cfg["services"][p.name]["restart"]
        code = p.popen.returncode
        if self.stop.is_set():
            return
        restart = policy == "always" or (policy == "on-failure" and code != 0)
        if restart and p.restarts < int(self.cfg["services"][p.name]["max_restarts"]):
            t0 = time.monotonic()
            new = standbys.promote(self, p.name)  # first: the go is what the restart waits for
            self.event("service.died", f"{p.name} exited with {exit_text(code)}; restarting", level=30,
                       service=p.name, exit_code=code)
            how = "its standby"
            if new is None:
                new = self._spawn(p.name)
                how = "a new process"
            new.restarts = p.restarts + 1
            self.event("service.restarted", f"{p.name} restarted (restart {new.restarts}, {how})", level=30,
                       service=p.name, restarts=new.restarts, spawn_ms=round((time.monotonic() - t0) * 1e3, 1),
                       standby=how == "its standby")
            return
        if code == 0 and policy in ("on-failure", "never"):
            # A clean exit is not a failure: the service is done, the run goes on without it.
            del self.procs[p.name]
            self._write_pids()
            self.event("service.exited", f"{p.name} exited cleanly (code 0, restart policy {policy}): "
                       "done, the run goes on without it", level=30, service=p.name, exit_code=code)
            return
        self.failed.append(f"{p.name} exited with {exit_text(code)} (restart policy {policy}, "
                           f"{p.restarts} restarts); see {p.log_path}:\n{_tail(p.log_path)}")
        self.event("service.failed", f"{p.name} exited with {exit_text(code)}", level=40, service=p.name)
        self.stop.set()

    def _flush_recorder(self, watermarks: dict[tuple[str, str], int]) -> None:
        if "recorder" not in self.procs:  # left out, or done (a clean exit: service.exited)
            return
        req = {"expect": [[t, s, q] for (t, s), q in sorted(watermarks.items())], "timeout": 20.0}
        replies = self.bus.session.get(RECORDER_FLUSH, payload=json.dumps(req).encode(), timeout=25.0)
        for r in replies:
            if r.ok is not None:
                ans = json.loads(r.ok.payload.to_bytes())
                if not ans.get("ok"):
                    self.failed.append(f"recorder missed messages: {ans.get('missing')[:5]}")
                return
        self.failed.append("recorder did not answer the flush request")

    def _stop_all(self) -> None:
        self.stop.set()
        timeout = float(self.cfg["run"]["stop_timeout"])
        for sb in self.standbys.values():  # they run nothing: at once, in parallel with the rest
            if sb.popen.poll() is None:
                sb.popen.send_signal(signal.SIGTERM)
        # Real time: one at a time in the declared stop order (the controller first: no more commands).
        # Lockstep: once the master has stopped stepping nobody publishes, so all at once, and the
        # observers (the recorder records what the others say as they stop; the ground station) after them.
        names = stop_order(list(self.procs))
        waves = [[n] for n in names]
        if self.lockstep and names:
            watch = {n for n in names if n in interfaces() and interface(n).observer}
            waves = [w for w in ([n for n in names if n not in watch], [n for n in names if n in watch]) if w]
        for wave in waves:
            live = [self.procs[n] for n in wave if self.procs[n].popen.poll() is None]
            for p in live:
                p.popen.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout
            for p in live:
                try:
                    p.popen.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s ignored SIGTERM for %.1f s: SIGKILL", p.name, timeout)
                    p.popen.kill()
                    p.popen.wait()
            for p in (self.procs[n] for n in wave):
                if p.popen.returncode not in (0, -signal.SIGTERM):
                    log.warning("%s exited with %s at shutdown", p.name, p.popen.returncode)
        for sb in self.standbys.values():
            try:
                sb.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                sb.popen.kill()
                sb.popen.wait()

def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


try:
    import zenoh as _zenoh

    _PUT = _zenoh.SampleKind.PUT
except Exception:  # pragma: no cover
    _PUT = None  # type: ignore[assignment]  # (zenoh absent: no sample is ever a put)
