"""deploy/: certificates, Zenoh configs, the access-control policy and the systemd units, on loopback.

The router runs as `rig router --config` (the deploy config with this test's certificate paths and a
free port); each role is a real Zenoh client with its certificate and user. The policy is checked
topic by topic against the contract (protocol/topics.py): only the controller may publish
rig/control/**, only the ground station operator commands, every rig member the rest; an observer
("foreign") may only post events; mismatched or unknown credentials get nothing or no connection.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from protocol.topics import TOPICS
from rig.config import load
from rig.runtime.ros2_graph import rig_key, zenoh_key, zenoh_keys
from tests.conftest import ROOT, free_port, rig_env, run_rig, summary

DEPLOY = ROOT / "deploy"
ROLES = ("vehicle", "controller", "ground", "foreign")


def deploy_copy(out: Path, port: int) -> Path:
    certs = out / "certs"
    subprocess.run([str(DEPLOY / "make-certs.sh"), str(certs)], check=True, capture_output=True, timeout=30)
    for src in (DEPLOY / "zenoh").iterdir():
        text = src.read_text().replace("/etc/flowdeck-rig/certs/", f"{certs}/")
        text = text.replace("/etc/flowdeck-rig/zenoh-users.txt", str(out / "zenoh-users.txt"))
        (out / src.name).write_text(text.replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}"))
    return out


@pytest.fixture(scope="module")
def deployed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    port = free_port()
    out = deploy_copy(tmp_path_factory.mktemp("deploy"), port)
    proc = subprocess.Popen([sys.executable, "-m", "rig.cli", "router", "--config", str(out / "router.json5")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=rig_env(), cwd=ROOT)
    try:
        line = proc.stdout.readline()
        assert f"listening on tls/127.0.0.1:{port}" in line, line
        yield out, f"tls/127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(10)


def client(out: Path, endpoint: str, cert_role: str, user: str | None = None, password: str | None = None,
           ca: Path | None = None) -> zenoh.Session:
    conf = zenoh.Config.from_file(str(out / f"client-{cert_role}.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password or f"{user}-test-password"))
    if ca is not None:
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(ca / "ca.pem")))
        conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(ca / f"{cert_role}.key")))
        conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(ca / f"{cert_role}.pem")))
    return zenoh.open(conf)


def allowed(key: str, role: str) -> bool:
    if role == "foreign":
        return key == "rig/events"
    if key.startswith("rig/control/"):
        return role == "controller"
    if key == "rig/ground/command":
        return role == "ground"
    return True


def concrete(key: str) -> str:
    return key.replace("*", "probe")


def test_access_control_matches_the_contract(deployed: tuple[Path, str]) -> None:
    out, ep = deployed
    got: dict[tuple[str, str], set[str]] = {}  # (role, tag) -> keys that reached the watcher
    cv = threading.Condition()

    def on_sample(sample: zenoh.Sample) -> None:
        role, _, tag = sample.payload.to_bytes().decode().partition("|")
        with cv:
            got.setdefault((role, tag), set()).add(rig_key(str(sample.key_expr)))
            cv.notify_all()

    keys = [concrete(t.key) for t in TOPICS]
    with client(out, ep, "ground") as watcher:
        subs = [watcher.declare_subscriber(k, on_sample) for k in zenoh_keys("rig/**")]
        senders = {role: client(out, ep, role) for role in ROLES}
        try:
            for role, session in senders.items():
                deadline = time.monotonic() + 10
                while True:  # until the router has the subscription: a marker gets through
                    session.put("rig/events", f"{role}|ready".encode())
                    with cv:
                        if cv.wait_for(lambda r=role: (r, "ready") in got, 0.2):
                            break
                    assert time.monotonic() < deadline, f"{role}: nothing reaches the watcher"
                for key in keys:  # the contract topics under their ROS 2 keys, the runtime's as they are
                    session.put(zenoh_key(key), f"{role}|probe".encode())
                # Same session, same link: the end marker arrives after everything sent before it.
                session.put("rig/events", f"{role}|end".encode())
                with cv:
                    assert cv.wait_for(lambda r=role: (r, "end") in got, 5.0), role
        finally:
            for s in senders.values():
                s.close()
            for sub in subs:
                sub.undeclare()
    for role in ROLES:
        want = {k for k in keys if allowed(k, role)}
        assert got.get((role, "probe"), set()) == want, (role, sorted(got.get((role, "probe"), set()) ^ want))
    assert "rig/control/thrust" in got[("controller", "probe")] and "rig/ground/command" in got[("ground", "probe")]


def test_mismatched_or_unknown_credentials(deployed: tuple[Path, str], tmp_path: Path) -> None:
    out, ep = deployed
    # A vehicle certificate with the controller's user and password matches no role: everything denied.
    with client(out, ep, "ground") as watcher:
        seen: list[str] = []
        subs = [watcher.declare_subscriber(k, lambda s: seen.append(rig_key(str(s.key_expr))))
                for k in zenoh_keys("rig/**")]
        with client(out, ep, "controller") as probe:  # a working sender, to know the route is up
            deadline = time.monotonic() + 10
            while "rig/events" not in seen:
                probe.put("rig/events", b"up")
                assert time.monotonic() < deadline
                time.sleep(0.05)
        with client(out, ep, "vehicle", user="controller") as mixed:
            for _ in range(20):
                mixed.put(zenoh_key("rig/control/thrust"), b"x")
                mixed.put(zenoh_key("rig/vehicle/odom"), b"x")
            mixed.liveliness().declare_token("rig/alive/vehicle-plant")
        threading.Event().wait(1.0)  # a denial can only be observed as silence
        for sub in subs:
            sub.undeclare()
    assert "rig/control/thrust" not in seen and "rig/vehicle/odom" not in seen
    with pytest.raises(zenoh.ZError):
        client(out, ep, "controller", user="controller", password="wrong")
    other = tmp_path / "other-ca"
    subprocess.run([str(DEPLOY / "make-certs.sh"), str(other), "controller"], check=True, capture_output=True)
    with pytest.raises(zenoh.ZError):
        client(out, ep, "controller", ca=other)  # a certificate from another CA: no TLS session


def test_deploy_configs_load() -> None:
    for path in (DEPLOY / "zenoh").glob("*.json5"):
        conf = zenoh.Config.from_file(str(path))
        assert json.loads(conf.get_json("mode")) in ("router", "client"), path
    for name in ("companion.toml", "ground.toml", "one-host.toml"):
        cfg = load(DEPLOY / name)
        if name != "one-host.toml":
            assert cfg["run"]["clock"] == "realtime" and cfg["zenoh"]["endpoint"].startswith("tls/")
            assert not cfg["zenoh"]["listen"]
    users = (DEPLOY / "zenoh" / "zenoh-users.txt").read_text().split()
    assert sorted(u.split(":")[0] for u in users) == sorted(ROLES)


def test_systemd_units_run_real_rig_commands() -> None:
    from rig.cli import build_parser
    from rig.services import interfaces

    units = sorted((DEPLOY / "systemd").glob("*.service"))
    assert {u.name for u in units} >= {"flowdeck-rig@.service", "flowdeck-rig-router.service",
                                       "flowdeck-rig-camera.service", "flowdeck-rig-mavlink.service"}
    for unit in units:
        lines = dict(line.split("=", 1) for line in unit.read_text().splitlines() if "=" in line
                     and not line.startswith("#"))
        argv = shlex.split(lines["ExecStart"])
        assert argv[0].endswith("/python") and argv[1] == "-m", unit
        if argv[2] == "rig.supervise.runner":
            assert argv[3] == "%i" and argv[4] == "/etc/flowdeck-rig/companion.toml"
            assert "controller" in interfaces()
        else:
            assert argv[2] == "rig.cli"
            args = build_parser().parse_args(argv[3:])  # the options exist and parse
            assert args.verb in ("router", "adapter")


def test_runner_refuses_lockstep_without_a_supervisor(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text("[run]\nclock = \"lockstep\"\n")
    proc = subprocess.run([sys.executable, "-m", "rig.supervise.runner", "controller", str(cfg)], capture_output=True,
                          text=True, timeout=30, env=rig_env(), cwd=ROOT)
    assert proc.returncode != 0 and 'set run.clock = "realtime"' in proc.stderr


def test_one_host_config_runs_the_rig(tmp_path: Path) -> None:
    proc = run_rig(tmp_path / "run", str(DEPLOY / "one-host.toml"), "--duration", "1.5", "--set",
                   'flow.mode="oracle"', timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    s = summary(tmp_path / "run")
    assert s["run"]["ok"] and s["counts"]["vehicle_odom"] > 100
