"""Lockstep, distributed: the services started by forking the supervisor instead of each in a new
interpreter (run.fork_start).

A new `python -m rig.supervise.runner` imports zenoh, numpy, the protocol and the runtime again, a
quarter of a second of CPU each; six of them at once on two cores held `rig up` back by seconds
before its first step. A forked child has them already and only imports its own node module.

It is still one OS process per service, the supervisor's child with its own pid, session and log
file, watched and signalled as a spawned one is (ForkedProcess is the part of subprocess.Popen that
the supervisor uses). The fork happens before the supervisor opens its Zenoh session and before it
starts a thread: a forked child must not inherit a runtime whose threads it does not have. Each
child opens its own session. Modules that start threads when imported (Rerun's) are not imported
by the supervisor, so the ground station imports Rerun in its child.
"""

from __future__ import annotations

import atexit
import contextlib
import io
import logging
import os
import signal
import subprocess
import sys
import threading
import traceback
from pathlib import Path

# What every service imports before its own node module (rig.supervise.runner and what it uses).
SHARED = ("numpy", "zenoh", "protocol.codec", "protocol.service_api", "rig.config", "rig.runtime.node",
          "rig.runtime.transport", "rig.runtime.exec_lockstep", "rig.runtime.logs", "rig.runtime.realtime",
          "rig.services", "rig.supervise.runner")


def why_not() -> str:
    """Why the supervisor cannot fork now ("" when it can): only a process without threads, save
    unnamed native ones (OpenBLAS's pool, which handles a fork; the threads of Zenoh's and Rerun's
    runtimes are named)."""
    if not hasattr(os, "fork"):
        return "no fork on this platform"
    if threading.active_count() > 1:
        return f"{threading.active_count() - 1} threads running"
    try:
        main = Path("/proc/self/comm").read_text().strip()
        named = sorted({Path(f"/proc/self/task/{t}/comm").read_text().strip()
                        for t in os.listdir("/proc/self/task")} - {main})
    except OSError:  # no /proc: the Python threads are all it can see
        named = []
    return f"native threads running ({', '.join(named)})" if named else ""


def preload() -> None:
    import importlib

    for name in SHARED:
        importlib.import_module(name)


class ForkedProcess:
    """A forked service as the supervisor sees it: pid, poll, wait, signals (as subprocess.Popen)."""

    stdin = None

    def __init__(self, pid: int, args: list[str]) -> None:
        self.pid = pid
        self.args = args
        self.returncode: int | None = None
        self._done = threading.Event()
        self._lock = threading.Lock()

    def start_reaper(self) -> None:
        """The thread that waits for the exit (once no more forks follow: see the module docstring)."""
        threading.Thread(target=self._reap, daemon=True, name=f"reap-{self.pid}").start()

    def _reap(self) -> None:
        # Wait for the exit without reaping (the zombie keeps the pid ours), then reap and set the
        # return code under the lock that send_signal takes: a signal never goes to a reused pid.
        os.waitid(os.P_PID, self.pid, os.WEXITED | os.WNOWAIT)
        with self._lock:
            _, status = os.waitpid(self.pid, 0)
            self.returncode = os.waitstatus_to_exitcode(status)
        self._done.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._done.wait(timeout):
            raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        with self._lock:
            if self.returncode is None:  # not reaped: the pid is still ours (alive or a zombie)
                with contextlib.suppress(ProcessLookupError):  # as subprocess.Popen
                    os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def fork_service(name: str, config: Path, log_path: Path) -> ForkedProcess:
    """Fork the runner of `name` (as `python -m rig.supervise.runner NAME CONFIG`, output to log_path)."""
    argv = [name, str(config)]
    for stream in (sys.stdout, sys.stderr):  # nothing buffered here may be written twice
        stream.flush()
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child (the tests see it through its log and exit code)
        _child(argv, fd)
    os.close(fd)
    return ForkedProcess(pid, [sys.executable, "-m", "rig.supervise.runner", *argv])


def _child(argv: list[str], fd: int) -> None:
    """The child: a new session, output to the log, the supervisor's signal handlers and exit hooks
    dropped, then the runner; never returns (os._exit: the supervisor's stack above is not ours)."""
    code = 1
    try:
        os.setsid()
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), line_buffering=True, write_through=True)
        sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), line_buffering=True, write_through=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        atexit._clear()
        logging.getLogger().handlers[:] = []
        sys.argv = [str(Path(__file__).with_name("runner.py")), *argv]
        from rig.supervise import runner

        code = runner.main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        # What the interpreter does at a normal exit: join the threads, run the exit hooks, flush.
        try:
            threading._shutdown()  # type: ignore[attr-defined]  # (the interpreter's own exit step)
            atexit._run_exitfuncs()
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)
