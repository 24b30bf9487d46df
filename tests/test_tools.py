"""rig top, rig echo, rig view and rig replay against real rigs (subprocesses, loopback Zenoh)."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest

from protocol import codec
from protocol import messages as m
from rig.record.analysis import messages, records
from rig.runtime import wire
from rig.runtime.ros2_graph import zenoh_key
from rig.tools.top import Stream, format_table
from rig.tools.view import rerun_executable
from tests.conftest import ROOT, RigProcess, rig_cmd, rig_env, run_rig


def rig_tool(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(rig_cmd(*args), capture_output=True, text=True, timeout=timeout, env=rig_env(), cwd=ROOT)


def parse_top(text: str) -> dict[tuple[str, str], dict[str, str]]:
    lines = text.strip().splitlines()
    head = lines[0].split()
    assert head[:3] == ["TOPIC", "PUBLISHER", "RATE(Hz)"], lines[0]
    return {(r[0], r[1]): dict(zip(head, r, strict=True)) for r in (line.split() for line in lines[1:])}


# ---------------------------------------------------------------- rig top / rig echo on a running rig
def test_top_and_echo_against_a_running_real_time_rig(tmp_path: Path) -> None:
    rig = RigProcess(tmp_path / "rt", "--clock", "realtime", "--set", "scenario.land_at=-1", "--set",
                     "flow.mode=oracle", "--duration", "60")
    endpoint = ["--set", f'zenoh.endpoint="{rig.endpoint}"']
    try:
        rig.wait_alive(["recorder", "vehicle-plant", "flow-estimator", "controller", "ground-station"])
        # A flow sample the controller must reject (non-finite), so that top has a rejection to show.
        bad = m.OpticalFlow(header=m.Header(), w=m.Vector3(x=math.nan), quality=1.0, source="test")
        pub = rig.session().declare_publisher(zenoh_key("rig/flow"))
        echo = rig_tool("echo", "rig/controller/status", *endpoint, "--count", "3", "--timeout", "20")
        for seq in range(1, 4):
            pub.put(codec.encode(bad), attachment=wire.attach("test", "rig/flow", seq, 0))
        top = rig_tool("top", *endpoint, "--once", "--window", "2")
    finally:
        log = rig.close()
    assert rig.proc.returncode == 0, log[-3000:]

    assert echo.returncode == 0, echo.stderr[-2000:]
    lines = [json.loads(line) for line in echo.stdout.splitlines()]
    assert len(lines) == 3
    assert all(x["topic"] == "rig/controller/status" and x["src"] == "controller" for x in lines)
    assert [x["seq"] for x in lines] == sorted({x["seq"] for x in lines})
    assert {x["msg"]["phase"] for x in lines} == {"hover"}

    assert top.returncode == 0, top.stderr[-2000:]
    rows = parse_top(top.stdout)
    odom = rows[("rig/vehicle/odom", "vehicle-plant")]
    assert 100.0 < float(odom["RATE(Hz)"]) < 140.0  # vehicle.odom_rate_hz = 120
    assert 0.0 <= float(odom["LATENCY(ms)"]) < 100.0 and odom["DROPS"] == "0"
    assert set(odom["SUBSCRIBERS"].split(",")) >= {"flow-estimator", "ground-station"}
    assert 12.0 < float(rows[("rig/controller/status", "controller")]["RATE(Hz)"]) < 18.0
    assert rows[("rig/flow", "flow-estimator")]["REJECTED"].startswith("controller:")

    unknown = rig_tool("echo", "rig/nope", *endpoint, "--count", "1", "--timeout", "1")
    assert unknown.returncode == 2 and "unknown topic" in unknown.stderr


def test_top_counts_sequence_gaps_per_publisher_and_follows_a_restart() -> None:
    st = Stream()
    for i, seq in enumerate((1, 2, 5, 6, 9)):
        st.add(i, wire.Meta("p", seq, i))
    assert st.drops == 4 and st.total == 5
    st.add(10, wire.Meta("p", 1, 10))  # the publisher restarted
    st.add(11, wire.Meta("p", 2, 11))
    assert st.drops == 4
    table = format_table([{"topic": "rig/flow", "publisher": "p", "rate_hz": 30.0, "latency_ms": None, "sim": True,
                           "drops": 4, "total": 7, "rejected": [], "subscribers": ["controller"]}])
    assert parse_top(table)[("rig/flow", "p")]["LATENCY(ms)"] == "sim"


# ---------------------------------------------------------------- a recorded lockstep run with vision in the loop
@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("recorded") / "run"
    # Latency with jitter on the images the estimator sees: replay must reproduce the shaping as well.
    proc = run_rig(out, "--duration", "2", "--set", "flow.mode=vision", "--set", "scenario.land_at=0.5",
                   "--set", 'links=[{topic="rig/camera/image", subscriber="flow-estimator", latency_ms=10, '
                   'jitter_ms=5}]')
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


def test_replay_with_a_replaced_flow_estimator_reproduces_the_recorded_flow(recorded: Path, tmp_path: Path) -> None:
    from rig.services import lockstep_order
    from tests.conftest import endpoint

    out = tmp_path / "replay"
    proc = rig_tool("replay", str(recorded / "rig.mcap"), "--replace", "flow-estimator", "--out", str(out),
                    "--set", f'zenoh.endpoint="{endpoint()}"', timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "rig/camera/image, rig/camera/info, rig/vehicle/imu into flow-estimator (lockstep)" in proc.stdout
    cfg = json.loads((out / "config.resolved.json").read_text())
    assert "order" not in cfg["lockstep"] and lockstep_order(cfg) == ["replay", "flow-estimator"]
    assert cfg["replay"]["topics"] == ["rig/camera/image", "rig/camera/info", "rig/vehicle/imu"]
    assert [s for s, v in cfg["services"].items() if v["enabled"]] == ["flow-estimator", "recorder", "replay"]
    new = out / "rig.mcap"
    assert {r.topic for r in records(new)} >= {"rig/flow", "rig/flow/tracks", "rig/camera/image"}
    assert not messages(new, "rig/vehicle/odom")  # only what the estimator consumes was replayed
    for topic in ("rig/flow", "rig/flow/tracks"):
        before, after = messages(recorded / "rig.mcap", topic), messages(new, topic)
        assert len(before) > 40 and {f.header.stamp.sec for f in before} == {0, 1}
        assert after == before, topic  # the estimator is deterministic: equal to the last bit
    assert {f.source for f in messages(new, "rig/flow")} == {"vision"}


def test_replay_into_a_running_rig_republishes_the_payloads(recorded: Path, tmp_path: Path) -> None:
    rig = RigProcess(tmp_path / "sink", "--clock", "realtime", "--duration", "60",
                     "--without", "moving-deck,vehicle-plant,camera-renderer,flow-estimator,controller,ground-station")
    try:
        rig.wait_alive(["recorder"])
        proc = rig_tool("replay", str(recorded / "rig.mcap"), "--topics", "rig/flow,rig/controller/status",
                        "--speed", "4", "--set", f'zenoh.endpoint="{rig.endpoint}"')
    finally:
        log = rig.close()
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert rig.proc.returncode == 0, log[-3000:]
    for topic in ("rig/flow", "rig/controller/status"):
        sent = [r.data for r in records(recorded / "rig.mcap", [topic])]
        got = [r.data for r in records(tmp_path / "sink" / "rig.mcap", [topic])]
        assert got == sent, topic


def test_view_opens_ground_rrd_or_converts_the_mcap(recorded: Path) -> None:
    proc = rig_tool("view", str(recorded), "--no-spawn")
    assert proc.returncode == 0 and proc.stdout.strip() == str(recorded / "ground.rrd"), proc
    proc = rig_tool("view", str(recorded / "rig.mcap"), "--no-spawn")
    assert proc.returncode == 0, proc.stderr[-2000:]
    rrd = Path(proc.stdout.strip())
    assert rrd == recorded / "rig.rrd" and rrd.stat().st_size > 0
    rerun = rerun_executable()
    assert subprocess.run([rerun, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    stats = subprocess.run([rerun, "rrd", "stats", str(rrd)], capture_output=True, text=True).stdout
    for entity in ("/rig/flow:", "/rig/camera/image:", "/rig/controller/status:"):
        assert entity in stats, entity
    missing = rig_tool("view", str(recorded / "nope"), "--no-spawn")
    assert missing.returncode == 2 and "nope" in missing.stderr


# ---------------------------------------------------------------- rig cmd reaches every service
def test_rig_cmd_puts_reach_the_services_peers_as_well_as_the_router() -> None:
    """Every operator command put that reached the router (the supervisor, which answers) also reaches
    a service (a peer linked only through that router, as on a rig): a short-lived `rig cmd` joins as a
    Zenoh client. As a peer its puts went only where gossip had linked it: the supervisor answered a
    link command that the services and the recorder never got."""
    import threading
    import time

    import zenoh

    from rig.config import defaults
    from rig.runtime.transport import open_bus, zenoh_config
    from rig.tools.tools import send_command
    from tests.conftest import endpoint

    cfg = defaults()
    cfg["zenoh"]["endpoint"] = endpoint()
    cv = threading.Condition()
    heard: dict[str, set[tuple[int, int]]] = {"router": set(), "service": set()}

    def note(who: str, att: bytes | None) -> None:
        meta = wire.unpack(att)
        assert meta is not None
        with cv:
            heard[who].add((meta.seq, meta.pub_ns))
            cv.notify_all()

    with zenoh.open(zenoh_config(cfg, listen=True)) as router:
        def on_router(sample: zenoh.Sample) -> None:
            att = sample.attachment
            note("router", att.to_bytes() if att is not None else None)
            cmd = codec.decode(m.GroundCommand, sample.payload.to_bytes())
            res = m.CommandResult(header=m.Header(), id=cmd.id, source="supervisor", accepted=True, message="ok")
            router.put(zenoh_key("rig/ground/command_result"), codec.encode(res))

        _sub = router.declare_subscriber(zenoh_key("rig/ground/command"), on_router)
        service = open_bus(cfg, service="controller")
        try:
            service.subscribe("rig/ground/command", lambda _k, _p, att: note("service", att))
            service.liveliness_token("rig/alive/controller")  # after the subscription, on the same link
            deadline = time.monotonic() + 30.0
            while not [r for r in router.liveliness().get("rig/alive/controller", timeout=1.0) if r.ok]:
                assert time.monotonic() < deadline, "the service never joined the router"
            for _ in range(3):
                assert send_command(cfg, "hover", []) == 0
                with cv:
                    ok = cv.wait_for(lambda: heard["router"] <= heard["service"], timeout=10.0)
                assert ok, f"puts the router got but the service did not: {sorted(heard['router'] - heard['service'])}"
            assert len(heard["router"]) >= 3
        finally:
            service.close()
