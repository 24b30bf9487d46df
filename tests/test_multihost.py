"""The rig across three "hosts": network namespaces joined by veth links, all traffic over TLS (mTLS,
user/password, access control) through `rig router` (deploy/zenoh/router.json5).

    vehicle ns  (10.77.1.2)  moving-deck, vehicle-plant, camera-renderer, flow-estimator (vision)
       | veth
    ground ns   (10.77.1.1, 10.77.2.1)  rig router, supervisor (lockstep master), ground-station, recorder
       | veth
    control ns  (10.77.2.2)  controller; and a foreign peer (certificate "foreign") that tries to command

Every process is a Zenoh client of the router at tls/10.77.1.1:7447 (the control namespace reaches it
through its default route). The supervisor starts the remote services with services.NAME.command =
["ip", "netns", "exec", NS] and gives each one its own certificate (services.NAME.zenoh_config).
A full lockstep landing and a real-time landing complete; during the real-time one the foreign peer
publishes thrust commands and the plant's counters show that none arrived.
Needs root (CI runs as root) and iproute2 (`make system-deps`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.conftest import ROOT, rig_env

ROUTER_IP = "10.77.1.1"
ENDPOINT = f"tls/{ROUTER_IP}:7447"

pytestmark = [
    pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI runs the tests as root)"),
    pytest.mark.skipif(shutil.which("ip") is None, reason="iproute2 (ip) is not installed: run `make system-deps`"),
]


def sh(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, text=True, timeout=20)


@dataclass
class Topology:
    vehicle: str
    ground: str
    control: str
    zenoh_dir: Path

    def exec(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]


@pytest.fixture(scope="module")
def topology(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Topology]:
    tag = f"{os.getpid() % 100000}"
    ns = Topology(f"rig7-{tag}-veh", f"rig7-{tag}-gnd", f"rig7-{tag}-ctl", tmp_path_factory.mktemp("zenoh"))
    links = [(f"r7v{tag}", f"r7V{tag}", ns.vehicle, "10.77.1.2", "10.77.1.1"),
             (f"r7c{tag}", f"r7C{tag}", ns.control, "10.77.2.2", "10.77.2.1")]
    made: list[str] = []
    try:
        for name in (ns.vehicle, ns.ground, ns.control):
            sh("ip", "netns", "add", name)
            made.append(name)
            sh("ip", "-n", name, "link", "set", "lo", "up")
        for host_end, gnd_end, remote, remote_ip, gnd_ip in links:
            sh("ip", "link", "add", host_end, "type", "veth", "peer", "name", gnd_end)
            sh("ip", "link", "set", host_end, "netns", remote)
            sh("ip", "link", "set", gnd_end, "netns", ns.ground)
            sh("ip", "-n", remote, "addr", "add", f"{remote_ip}/24", "dev", host_end)
            sh("ip", "-n", ns.ground, "addr", "add", f"{gnd_ip}/24", "dev", gnd_end)
            sh("ip", "-n", remote, "link", "set", host_end, "up")
            sh("ip", "-n", ns.ground, "link", "set", gnd_end, "up")
            sh("ip", "-n", remote, "route", "add", "default", "via", gnd_ip)
        write_deploy(ns.zenoh_dir)
        yield ns
    finally:
        for name in made:
            kill_namespace_processes(name)
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=20)
    leftover = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"rig7-{tag}-" not in leftover, leftover


def kill_namespace_processes(ns: str) -> None:
    """The processes this test started in its own namespace (if a failure left any), by pid."""
    pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
    for pid in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(pid), 9)


def write_deploy(out: Path) -> None:
    """deploy/make-certs.sh and the deploy/zenoh configs, with the certificate paths of this test."""
    certs = out / "certs"
    sh(str(ROOT / "deploy" / "make-certs.sh"), str(certs), "--san", ROUTER_IP)
    for src in (ROOT / "deploy" / "zenoh").iterdir():
        text = src.read_text().replace("/etc/flowdeck-rig/certs/", f"{certs}/")
        text = text.replace("/etc/flowdeck-rig/zenoh-users.txt", str(out / "zenoh-users.txt"))
        (out / src.name).write_text(text)


def rig_config(ns: Topology, path: Path, extra: str = "") -> Path:
    z = ns.zenoh_dir
    lines = [
        "[run]", "duration = 40.0", "[zenoh]", f'endpoint = "{ENDPOINT}"', f'config = "{z / "client-ground.json5"}"',
        "listen = false", "[vehicle]", "initial_position = [0.0, 0.0, -1.0]", "[scenario]", "land_at = 1.0",
        "[controller.landing]", "omega_star = 0.5",
    ]
    for svc in ("moving-deck", "vehicle-plant", "camera-renderer", "flow-estimator"):
        lines += [f'[services.{svc}]', f"command = {json.dumps(ns.exec(ns.vehicle))}",
                  f'zenoh_config = "{z / "client-vehicle.json5"}"']
    lines += ["[services.controller]", f"command = {json.dumps(ns.exec(ns.control))}",
              f'zenoh_config = "{z / "client-controller.json5"}"']
    path.write_text("\n".join(lines) + "\n" + extra)
    return path


@pytest.fixture(scope="module")
def router(topology: Topology) -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen([*topology.exec(topology.ground), sys.executable, "-m", "rig.cli", "router", "--config",
                             str(topology.zenoh_dir / "router.json5")], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=rig_env(), cwd=ROOT)
    try:
        line = proc.stdout.readline()  # printed once the session listens
        assert "listening on tls/0.0.0.0:7447" in line, line + (proc.stdout.read() if proc.poll() is not None else "")
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()


def rig_up(ns: Topology, cfg: Path, out: Path, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([*ns.exec(ns.ground), sys.executable, "-m", "rig.cli", "up", str(cfg), "--out", str(out),
                             *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=rig_env(),
                            cwd=ROOT)


def finished(proc: subprocess.Popen[str], timeout: float) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
        raise AssertionError(f"did not finish within {timeout} s:\n{out[-4000:]}") from None
    return out


def check_landing(out: Path, log: str) -> dict:
    s = json.loads((out / "summary.json").read_text())
    assert s["run"]["ok"], log[-4000:]
    assert s["run"]["stop_reason"] == "touchdown", s["run"]
    assert s["touchdown"] is not None and 0.0 < s["touchdown"]["vertical_speed"] <= 0.3, s["touchdown"]
    assert s["counts"]["vehicle_odom"] > 100 and s["counts"]["flow"] > 50
    return s


def test_lockstep_landing_across_three_namespaces_through_the_tls_router(topology: Topology, router, tmp_path: Path):
    out = tmp_path / "lockstep"
    cfg = rig_config(topology, tmp_path / "rig.toml")
    log = finished(rig_up(topology, cfg, out, "--clock", "lockstep"), 150)
    s = check_landing(out, log)
    assert s["run"]["clock"] == "lockstep" and s["run"]["sim_end_s"] > 3.0 and s["run"]["steps"] > 100
    from rig.record.analysis import messages

    sources = {f.source for f in messages(out / "rig.mcap", "rig/flow")}
    assert sources == {"vision"}  # the camera-renderer / flow-estimator pair in the vehicle namespace


def test_real_time_landing_and_foreign_thrust_commands_never_reach_the_plant(topology: Topology, router,
                                                                             tmp_path: Path) -> None:
    out = tmp_path / "realtime"
    cfg = rig_config(topology, tmp_path / "rig.toml")
    # Land a little later and stay after touchdown: the foreign peer reads the plant's counters meanwhile.
    cfg.write_text(cfg.read_text().replace("land_at = 1.0", "land_at = 5.0\nstop_after_touchdown = 2.0"))
    rig = rig_up(topology, cfg, out, "--clock", "realtime")
    foreign = subprocess.Popen([*topology.exec(topology.control), sys.executable, "-m", "tests.netns_foreign",
                                str(topology.zenoh_dir / "client-foreign.json5"), ENDPOINT, "2.0"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=rig_env(), cwd=ROOT)
    f_out, f_err = foreign.communicate(timeout=90)
    where = {}
    if rig.poll() is None:  # the services run in the namespaces the config put them in
        pids = json.loads((out / "processes.json").read_text())["services"]
        for svc in ("vehicle-plant", "camera-renderer", "controller", "recorder"):
            where[svc] = subprocess.run(["ip", "netns", "identify", str(pids[svc])], capture_output=True,
                                        text=True).stdout.strip()
    log = finished(rig, 120)
    assert where == {"vehicle-plant": topology.vehicle, "camera-renderer": topology.vehicle,
                     "controller": topology.control, "recorder": topology.ground}, where
    assert foreign.returncode == 0, f_err[-3000:] + f_out
    report = json.loads(f_out.strip().splitlines()[-1])
    stats = report["plant_thrust_stats"]
    assert report["sent"] > 60
    assert stats["by_source"].get("intruder", 0) == 0 and stats["by_source"].get("controller", 0) > 10, stats
    assert stats["received"] == stats["by_source"]["controller"] and stats["rejected"] == {}
    check_landing(out, log)
    from rig.record.analysis import messages

    mcap = out / "rig.mcap"
    assert {f.source for f in messages(mcap, "rig/flow")} == {"vision"}
    probes = [e for e in messages(mcap, "rig/events") if e.code == "foreign.probe"]
    assert len(probes) == 1 and probes[0].source == "intruder"  # the foreign peer was connected and heard
    from rig.record.analysis import records

    seqs = [r.seq for r in records(mcap, ["rig/control/thrust"])]
    # Only the controller's stream was recorded: one run of consecutive sequence numbers (from the first the
    # recorder heard); an intruder's commands would repeat numbers.
    assert len(seqs) > 30 and sorted(seqs) == list(range(min(seqs), min(seqs) + len(seqs)))
