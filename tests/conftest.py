"""Shared test helpers: free loopback ports and a `rig up` subprocess runner."""

from __future__ import annotations

import hashlib
import json
import os
import socket
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any, ClassVar

import pytest
import zenoh

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def zenoh_router(ep: str) -> zenoh.Session:
    """A Zenoh router listening on `ep`, multicast scouting off (the supervisor's part in a test)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def rig_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def rig_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli", *args]


def run_rig(out: Path, *args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    """`rig up` as a real process on its own loopback endpoint; returns the finished process."""
    cmd = rig_cmd("up", "--out", str(out), "--set", f'zenoh.endpoint="{endpoint()}"', *args)
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=rig_env(), cwd=ROOT)


def summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def topic_digests(mcap: Path) -> dict[str, str]:
    """sha256 over each topic's payloads in publication order (per publisher, by seq)."""
    from rig.record.analysis import records

    per: dict[str, list[tuple[int, int, bytes]]] = defaultdict(list)
    for r in records(mcap):
        per[r.topic].append((r.log_ns, r.seq, r.data))
    out = {}
    for topic, items in per.items():
        h = hashlib.sha256()
        for _t, _s, data in sorted(items, key=lambda x: (x[0], x[1], x[2])):
            h.update(data)
        out[topic] = h.hexdigest()
    return out


def file_order(mcap: Path) -> dict[str, list[tuple[int, bytes]]]:
    """Per topic, (log time, payload) of every message in the order the file holds them."""
    from mcap.reader import make_reader

    from rig.record.channel_names import channel_key

    per: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
    with open(mcap, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            per[channel_key(channel.topic)].append((message.log_time, message.data))
    return dict(per)


@pytest.fixture
def rig_root() -> Path:
    return ROOT


class RigProcess:
    """A `rig up` running in the background, with a Zenoh session on its endpoint for the test.

    A test that fails gets the tails of its rigs' logs in its report (pytest_runtest_makereport)."""

    started: ClassVar[list[RigProcess]] = []  # by the running test

    def __init__(self, out: Path, *args: str, at: str | None = None) -> None:
        import time

        self.out = out
        self.log: str | None = None
        RigProcess.started.append(self)
        self.endpoint = at or endpoint()  # at: a given endpoint (e.g. on a veth address)
        self.proc = subprocess.Popen(rig_cmd("up", "--out", str(out), "--set", f'zenoh.endpoint="{self.endpoint}"',
                                             *args), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, env=rig_env(), cwd=ROOT)
        self.t0 = time.monotonic()
        self._session = None

    def session(self):
        import zenoh

        if self._session is None:
            conf = zenoh.Config()
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("connect/timeout_ms", "-1")  # the rig may not listen yet
            self._session = zenoh.open(conf)
        return self._session

    def pids(self) -> dict[str, int]:
        path = self.out / "processes.json"
        return json.loads(path.read_text())["services"] if path.exists() else {}

    def standby_pids(self) -> dict[str, int]:
        path = self.out / "processes.json"
        return json.loads(path.read_text()).get("standby", {}) if path.exists() else {}

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Until the supervisor reports every service up (its rig/ready liveliness token)."""
        self.wait_alive([], timeout, key="rig/ready")

    def wait_alive(self, names: list[str], timeout: float = 30.0, key: str = "rig/alive/*") -> None:
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.proc.stdout.read()
            replies = [r for r in self.session().liveliness().get(key, timeout=1.0) if r.ok is not None]
            alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies}
            if replies and set(names) <= alive:
                return
        raise AssertionError(f"not alive after {timeout} s: {set(names) - alive}")

    def close(self, sig: int = 2, timeout: float = 30.0) -> str:
        import signal as _signal

        if self._session is not None:
            self._session.close()
            self._session = None
        if self.proc.poll() is None:
            self.proc.send_signal(sig or _signal.SIGINT)
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        self.log = out
        return out

    def diagnosis(self, lines: int = 12) -> str:
        """The supervisor's output and the last lines of every service's log."""
        parts = [f"rig up --out {self.out}: exit {self.proc.poll()}",
                 "\n".join((self.log or "(still running)").splitlines()[-3 * lines:])]
        for path in sorted((self.out / "logs").glob("*.log")):
            tail = path.read_text(errors="replace").splitlines()[-lines:]
            parts.append(f"--- {path.name}\n" + "\n".join(tail))
        return "\n".join(parts)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    report = (yield).get_result()
    if call.when == "setup":
        RigProcess.started.clear()
    elif call.when == "call" and report.failed:
        for rig in RigProcess.started:
            report.sections.append((f"rig logs: {rig.out.name}", rig.diagnosis()))


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); it is gone for every purpose that matters here.
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def declared(name: str = "t", **kw: Any) -> Any:
    """A test node's declared interface (rig.runtime.declared.ad_hoc): a Node needs one to publish or subscribe."""
    from rig.runtime.declared import ad_hoc

    return ad_hoc(name, **kw)


def inline_nodes(cfg: dict[str, Any], hub: Any, names: list[str]) -> dict[str, Any]:
    """The named services' nodes on an in-memory hub, set up and started, for an inline lockstep run."""
    from rig.runtime.node import Node
    from rig.runtime.transport import MemoryBus
    from rig.services import setup_function

    nodes = {}
    for name in names:
        node = Node(name, cfg, MemoryBus(hub), lockstep=True)
        setup_function(name)(node)
        node.start()
        nodes[name] = node
    return nodes
