"""flow-estimator node: publishes the average optical flow w on rig/flow.

flow.mode = "oracle": w from ground truth plus noise (eqs 7, 23), at flow.rate_hz.
flow.mode = "vision": pyramidal Lucas-Kanade on rig/camera/image with gyro derotation (eq 6).
"""

from __future__ import annotations

from typing import Any

from protocol import frames
from protocol import messages as m
from protocol.service_api import ServiceNode
from protocol.stamps import to_ns, to_time
from protocol.topics import DECK_ODOM, FLOW, VEHICLE_ODOM
from services.flow_estimator.oracle import OracleFlow


def setup(node: ServiceNode) -> None:
    if node.cfg["flow"]["mode"] == "vision":
        from services.flow_estimator.vision_node import setup_vision

        setup_vision(node)
        return
    setup_oracle(node)


def setup_oracle(node: Any) -> None:
    fc = node.cfg["flow"]
    oracle = OracleFlow(fc["noise"], node.cfg["run"]["seed"])
    pub = node.publisher(FLOW)
    latest: dict[str, Any] = {"vehicle": None, "deck": None, "prev_ns": None}

    def on_vehicle(msg: m.Odometry) -> None:
        latest["vehicle"] = msg

    def on_deck(msg: m.Odometry) -> None:
        latest["deck"] = msg

    def tick() -> None:
        veh, deck = latest["vehicle"], latest["deck"]
        if veh is None or deck is None:
            return
        t_ns = to_ns(veh.header.stamp)
        if latest["prev_ns"] is not None and t_ns <= latest["prev_ns"]:
            return  # no new truth sample since the last flow
        dt = (t_ns - to_ns(deck.header.stamp)) / 1e9
        dv = deck.twist.twist.linear
        deck_z = deck.pose.pose.position.z + dv.z * dt  # deck extrapolated to the vehicle stamp
        p, v = veh.pose.pose.position, veh.twist.twist.linear
        sample = oracle.measure((p.x, p.y, p.z), (v.x, v.y, v.z), deck_z, (dv.x, dv.y, dv.z))
        w = sample.w if sample is not None else (0.0, 0.0, 0.0)
        msg = m.OpticalFlow(
            header=m.Header(stamp=to_time(t_ns), frame_id=frames.WORLD),
            stamp_prev=to_time(latest["prev_ns"] if latest["prev_ns"] is not None else t_ns),
            w=m.Vector3(x=w[0], y=w[1], z=w[2]), n_points=0, n_tracked=0,
            quality=1.0 if sample is not None else 0.0, residual=0.0,
            status=m.OpticalFlow.STATUS_OK if sample is not None else m.OpticalFlow.STATUS_FAILED,
            source="oracle")
        latest["prev_ns"] = t_ns
        pub.publish(msg)

    node.subscribe(VEHICLE_ODOM, on_vehicle)  # standard checks by the runtime (rig.runtime.validation)
    node.subscribe(DECK_ODOM, on_deck)
    node.timer("oracle", tick)
    node.on_params(lambda: {"mode": "oracle", "noise": fc["noise"], "rate_hz": fc["rate_hz"]})
