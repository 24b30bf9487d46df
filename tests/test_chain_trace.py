"""bench/chain_latency.py's per-command linking, on traces built by hand: each thrust command the plant
got is followed back through the chain message by message, and its rig-added latency is the sum of the
two timer latenesses and the three hops (put done -> callback), not the compute between them."""

from __future__ import annotations

import json

from bench.chain_latency import linked_commands
from protocol import messages as m
from rig.config import defaults
from rig.runtime.node import Node
from rig.runtime.transport import MemoryBus, MemoryHub

MS = 1_000_000


def chain(t0: int, seq: int, *, cam_late: int, img_hop: int, flow_hop: int, ctl_late: int, thr_hop: int
          ) -> dict[str, dict[str, list[tuple]]]:
    """One exposure at t0 -> one command; compute of 3, 4 and 1 ms in the renderer, estimator, controller."""
    img_put = t0 + cam_late + 3 * MS
    img_arr = img_put + img_hop  # the estimator's time at the delivery: its flow's publication time
    flow_put = img_arr + 4 * MS
    flow_cb = flow_put + flow_hop
    due = flow_cb + 10 * MS  # the controller's next tick (the wait for it is the loop's design)
    thr_put = due + ctl_late + 1 * MS
    return {
        "camera-renderer": {"timer": [(t0, t0 + cam_late)], "tx": [(seq, t0, img_put)]},
        "flow-estimator": {"rx": [("camera-renderer", seq, t0, img_arr, img_arr)], "tx": [(seq, img_arr, flow_put)]},
        "controller": {"rx": [("flow-estimator", seq, img_arr, flow_cb, flow_cb)], "timer": [(due, due + ctl_late)],
                       "tx": [(seq, due, thr_put)]},
        "vehicle-plant": {"rx": [("controller", seq, due, thr_put + thr_hop, thr_put + thr_hop)]},
    }


def merged(*chains: dict[str, dict[str, list[tuple]]]) -> dict[str, dict[str, dict[str, list[tuple]]]]:
    topic = {("camera-renderer", "tx"): "rig/camera/image", ("flow-estimator", "rx"): "rig/camera/image",
             ("flow-estimator", "tx"): "rig/flow", ("controller", "rx"): "rig/flow",
             ("controller", "tx"): "rig/control/thrust", ("vehicle-plant", "rx"): "rig/control/thrust"}
    out: dict[str, dict[str, dict[str, list[tuple]]]] = {}
    for c in chains:
        for svc, kinds in c.items():
            for kind, rows in kinds.items():
                key = "0" if kind == "timer" else topic[(svc, kind)]
                out.setdefault(svc, {"rx": {}, "tx": {}, "timer": {}})[kind].setdefault(key, []).extend(rows)
    for svc in ("camera-renderer", "flow-estimator", "controller", "vehicle-plant"):
        out.setdefault(svc, {"rx": {}, "tx": {}, "timer": {}})
    return out


def test_each_command_is_linked_to_its_exposure_and_only_the_rigs_time_counts() -> None:
    a = chain(1000 * MS, 1, cam_late=100_000, img_hop=200_000, flow_hop=300_000, ctl_late=50_000, thr_hop=150_000)
    b = chain(1033 * MS, 2, cam_late=0, img_hop=6 * MS, flow_hop=0, ctl_late=0, thr_hop=0)
    res = linked_commands(merged(a, b))
    assert res["linked"] == 2 and res["unlinked"] == {}
    assert res["total"]["median_ms"] == 0.8  # a: 0.1 + 0.2 + 0.3 + 0.05 + 0.15 ms; the compute is not counted
    assert res["total"]["max_ms"] == 6.0 and res["image_hop"]["max_ms"] == 6.0


def test_a_command_whose_flow_came_from_no_image_seen_is_unlinked_not_guessed() -> None:
    a = chain(1000 * MS, 1, cam_late=0, img_hop=MS, flow_hop=0, ctl_late=0, thr_hop=0)
    a["flow-estimator"]["rx"] = []  # the image delivery fell out of the estimator's ring
    res = linked_commands(merged(a))
    assert res["linked"] == 0 and res["unlinked"] == {"image of the flow": 1}


def test_the_trace_is_answered_only_when_realtime_trace_is_on() -> None:
    cfg = defaults()
    cfg["run"]["clock"] = "realtime"
    off = Node("controller", cfg, MemoryBus(MemoryHub()), lockstep=False)
    assert json.loads(off._on_param_query("trace", None)) == {"service": "controller", "error": "realtime.trace is off"}
    cfg["realtime"]["trace"] = True
    on = Node("controller", cfg, MemoryBus(MemoryHub()), lockstep=False)
    on.publisher("rig/control/thrust").publish(m.ThrustCommand())
    trace = json.loads(on._on_param_query("trace", None))["trace"]
    (seq, pub_ns, done), = trace["tx"]["rig/control/thrust"]
    assert seq == 1 and pub_ns == on.now_ns() and done >= pub_ns
