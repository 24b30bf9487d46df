"""A `rig up` in the background for the reliability benches (bench/fuzz.py, soak.py, faults.py).

The same shape as tests/conftest.RigProcess, without pytest: the rig on its own loopback endpoint,
a Zenoh client session on it for the bench, the service pids from processes.json.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class RigRun:
    def __init__(self, out: Path, *args: str) -> None:
        self.out = out
        self.endpoint = free_endpoint()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.log_path = out.parent / f"{out.name}.rig.log"
        out.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in close()
        self.proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "up", "--out", str(out), "--set",
                                      f'zenoh.endpoint="{self.endpoint}"', *args], stdout=self._log,
                                     stderr=subprocess.STDOUT, env=env, cwd=ROOT)
        self._session: Any = None

    def session(self) -> Any:
        import zenoh

        if self._session is None:
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("connect/timeout_ms", "-1")
            self._session = zenoh.open(conf)
        return self._session

    def alive(self) -> set[str]:
        replies = self.session().liveliness().get("rig/alive/*", timeout=1.0)
        return {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}

    def wait_ready(self, timeout: float = 90.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"rig exited with {self.proc.returncode}; see {self.log_path}")
            replies = [r for r in self.session().liveliness().get("rig/ready", timeout=1.0) if r.ok is not None]
            if replies:
                return
        raise RuntimeError(f"rig not ready after {timeout} s; see {self.log_path}")

    def pids(self) -> dict[str, int]:
        return json.loads((self.out / "processes.json").read_text())["services"]

    def close(self, timeout: float = 60.0) -> int:
        if self._session is not None:
            self._session.close()
            self._session = None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._log.close()
        return self.proc.returncode
