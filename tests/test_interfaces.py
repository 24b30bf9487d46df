"""Declared service interfaces (protocol.interface, rig.services): the node holds a service to its
declaration, and the graph (orders, config, docs) is derived from the declarations."""

from __future__ import annotations

import subprocess
import sys
import threading
from typing import Any

import pytest

from protocol import messages as m
from protocol.interface import UndeclaredService, UndeclaredTopic, applies
from protocol.topics import BY_KEY, CONTROL_THRUST, EVENTS, FLOW, VEHICLE_IMU
from rig.config import defaults
from rig.config_schema import SERVICES
from rig.runtime import wire
from rig.runtime.node import Node
from rig.runtime.ros2_graph import rig_key, zenoh_keys
from rig.runtime.transport import MemoryBus, MemoryHub
from rig.services import (
    RUNTIME_OUTPUTS,
    interface,
    interfaces,
    is_runtime_topic,
    lockstep_order,
    publishers_of,
    stop_order,
)
from rig.services import setup_function as service_setup
from tests.conftest import ROOT, RigProcess, declared, inline_nodes


def test_a_node_refuses_what_its_service_did_not_declare() -> None:
    node = Node("controller", defaults(), MemoryBus(MemoryHub()), lockstep=True)
    node.publisher(CONTROL_THRUST)  # declared
    node.publisher(EVENTS)  # the runtime's own
    with pytest.raises(UndeclaredTopic, match="controller publishes rig/flow"):
        node.publisher(FLOW)
    node.subscribe(FLOW, lambda msg: None)
    with pytest.raises(UndeclaredTopic, match="controller subscribes to rig/camera/image"):
        node.subscribe("rig/camera/image", lambda msg: None)
    with pytest.raises(UndeclaredTopic, match="may not pass validate="):
        node.subscribe(VEHICLE_IMU, lambda msg: None, validate=lambda msg: None)
    with pytest.raises(UndeclaredTopic, match="timer 'fast'"):
        node.timer("fast", lambda: None)


def test_an_input_declared_for_another_configuration_is_refused() -> None:
    cfg = defaults()
    cfg["flow"]["mode"] = "oracle"
    node = Node("flow-estimator", cfg, MemoryBus(MemoryHub()), lockstep=True)
    with pytest.raises(UndeclaredTopic, match=r"only when flow\.mode = 'vision'"):
        node.subscribe("rig/camera/image", lambda msg: None, validate=lambda msg: None)
    with pytest.raises(UndeclaredTopic, match="must pass its own check"):
        Node("flow-estimator", defaults(), None, lockstep=True).subscribe("rig/camera/info", lambda msg: None)


def test_an_undeclared_service_cannot_start() -> None:
    with pytest.raises(UndeclaredService, match="'wind-tunnel' is not declared"):
        Node("wind-tunnel", defaults(), None, lockstep=True)
    proc = subprocess.run([sys.executable, "-m", "rig.supervise.runner", "wind-tunnel", "resolved.json"],
                          capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 2 and "'wind-tunnel' is not declared" in proc.stderr, proc.stderr


@pytest.mark.parametrize("mode", ["vision", "oracle", "oracle+gust"])
def test_each_service_uses_exactly_what_it_declares(mode: str, tmp_path: Any) -> None:
    """Each service's setup on a node: it publishes and subscribes to exactly its declared topics that
    apply in this configuration (nothing undeclared, nothing declared that it leaves unused)."""
    cfg = defaults()
    cfg["flow"]["mode"] = mode.removesuffix("+gust")
    cfg["services"]["wind-gust"]["enabled"] = mode.endswith("+gust")
    cfg["run"]["out"] = str(tmp_path)
    cfg["ground"]["viewer"] = "none"
    for name in ("moving-deck", "vehicle-plant", "camera-renderer", "flow-estimator", "controller",
                 "ground-station", "wind-gust"):
        decl = interface(name)
        if not cfg["services"][name]["enabled"] or (decl.needed is not None and not decl.needed(cfg)):
            continue
        node = Node(name, cfg, MemoryBus(MemoryHub()), lockstep=True)
        service_setup(name)(node)
        declared_in = {i.topic for i in decl.inputs if applies(i.when, cfg)}
        declared_out = {o.topic for o in decl.outputs if applies(o.when, cfg)}
        assert set(node._subs) == declared_in, name
        assert {k for k in node._pubs if not is_runtime_topic(k)} == declared_out, name
        node.close()


def test_on_the_wire_every_publisher_publishes_only_its_declared_topics(tmp_path: Any) -> None:
    """A whole lockstep rig over Zenoh: the publisher named in each message's runtime header declares
    the topic (or it is one of the runtime's own), and every declared contract topic is heard."""
    rig = RigProcess(tmp_path / "run", "--set", "scenario.land_at=-1", "--duration", "30")
    seen: dict[str, set[str]] = {}
    lock = threading.Lock()
    started = [d for d in interfaces().values() if d.enabled and (d.needed is None or d.needed(defaults()))]
    wanted = {o.topic for d in started for o in d.outputs
              if o.topic in BY_KEY and BY_KEY[o.topic].rate_hz > 0 and applies(o.when, defaults())}
    all_heard = threading.Event()

    def on_sample(sample: Any) -> None:
        key = rig_key(str(sample.key_expr))
        meta = wire.unpack(bytes(sample.attachment) if sample.attachment is not None else None, key)
        if meta is None:
            return
        with lock:
            seen.setdefault(meta.src, set()).add(key)
            if wanted <= set().union(*seen.values()):
                all_heard.set()

    try:
        subs = [rig.session().declare_subscriber(k, on_sample) for k in zenoh_keys("rig/**")]
        assert all_heard.wait(120), f"not heard: {wanted - set().union(*seen.values())}"
        for sub in subs:
            sub.undeclare()
    finally:
        out = rig.close()
    with lock:
        for src, keys in seen.items():
            for key in keys:
                assert src in publishers_of(key) or key.startswith(("rig/lockstep/", "rig/param/")), \
                    f"{src} published {key}, which it does not declare\n{out[-2000:]}"


def test_the_graph_is_derived_from_the_declarations() -> None:
    decls = interfaces()
    assert tuple(decls) == SERVICES
    assert set(defaults()["services"]) == set(decls)
    order = lockstep_order()
    assert order == sorted((d.name for d in decls.values() if d.lockstep is not None),
                           key=lambda n: decls[n].lockstep or 0)
    assert order[0] == "replay" and order[-1] == "controller"  # producers first, the controller last
    stops = stop_order(list(decls))
    assert stops.index("controller") == 1 and stops[-1] == "recorder"  # after the replay, no more commands
    # Every declared topic is in the topic table; every contract topic has a declared publisher.
    for d in decls.values():
        for key in [i.topic for i in d.inputs] + [o.topic for o in d.outputs]:
            assert key == "rig/**" or key in BY_KEY, (d.name, key)
    for t in BY_KEY.values():
        if not t.internal and t.key not in ("rig/rejected",):
            assert publishers_of(t.key), t.key
    assert set(RUNTIME_OUTPUTS) <= set(BY_KEY)


def test_a_services_defaults_come_from_its_declaration() -> None:
    cfg = defaults()
    for name, d in interfaces().items():
        assert cfg["services"][name]["enabled"] == d.enabled
        assert cfg["services"][name]["sched"] == d.sched.policy
        assert cfg["services"][name]["priority"] == d.sched.priority


def test_a_lockstep_run_steps_the_declared_participants_only() -> None:
    """The master steps the participants the declarations order, in that order, in a real (in-memory)
    run of the oracle chain; the ground station and recorder are not stepped."""
    from rig.runtime.lockstep import InlineStepper, Master

    cfg = defaults()
    cfg["flow"]["mode"] = "oracle"
    hub = MemoryHub()
    order = lockstep_order(cfg)
    assert order == ["moving-deck", "vehicle-plant", "flow-estimator", "controller"]
    nodes = inline_nodes(cfg, hub, order)
    thrusts: list[int] = []
    MemoryBus(hub).subscribe(CONTROL_THRUST, lambda k, p, a: thrusts.append(1))
    Master(cfg, order, InlineStepper(nodes), MemoryBus(hub)).run(1.0)
    assert len(thrusts) == 16  # the controller's declared timer at controller.rate_hz, t = 0, 1/15, .. 1 s


def test_test_nodes_declare_too() -> None:
    node = Node("t", defaults(), MemoryBus(MemoryHub()), lockstep=True, interface=declared(outputs=(FLOW,)))
    node.publisher(FLOW).publish(m.OpticalFlow())
    with pytest.raises(UndeclaredTopic):
        node.publisher(CONTROL_THRUST)


def test_the_docs_tables_are_generated_from_the_declarations() -> None:
    from rig.tools.docs import protocol_md
    from rig.tools.docs_services import BEGIN, fill_hardware, unknown_topics

    hardware = (ROOT / "docs" / "hardware.md").read_text()
    assert fill_hardware(hardware) == hardware, "run `rig docs`"
    for name, decl in interfaces().items():
        if decl.inputs or decl.outputs:
            if name in ("ground-station", "recorder", "replay"):
                continue  # observers and the replayer: no contract table
            assert BEGIN.format(name=name) in hardware, name
    assert unknown_topics() == []
    proto = protocol_md()
    assert "| **controller** | `rig/flow`" in proto  # the services table, from the declarations
    assert "| `rig/control/thrust` | `rig_msgs/msg/ThrustCommand` | controller | vehicle-plant |" in proto


def test_the_supervisors_orders_come_from_the_declarations(tmp_path: Any) -> None:
    from rig.supervise.supervisor import Supervisor

    cfg = defaults()
    cfg["run"]["clock"] = "realtime"
    sup = Supervisor(cfg, tmp_path)
    stages = sup._start_stages()
    assert [sorted({interface(n).start_stage for n in s}) for s in stages] == [[0], [1], [2]]
    assert stages[0] == ["recorder"] and stages[-1] == ["controller"]  # every stream recorded; the flight last
    cfg["services"]["wind-gust"]["enabled"] = True
    assert "wind-gust" in Supervisor(cfg, tmp_path).services  # declared, enabled: started, nothing else to edit
    lock = Supervisor(defaults(), tmp_path)
    assert lock.participants == lockstep_order(defaults()) and lock._start_stages() == [lock.services]
