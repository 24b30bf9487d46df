"""controller node: maps rig/flow, deck info, contact and operator commands to the Controller,
and publishes the thrust command (eq 8 / eq 25) and the status at controller.rate_hz."""

from __future__ import annotations

import math
from typing import Any

from protocol import frames
from protocol import messages as m
from protocol.schema_fields import from_config
from protocol.service_api import ServiceNode
from protocol.topics import CONTROL_THRUST, CONTROLLER_STATUS, DECK_INFO, FLOW, VEHICLE_CONTACT, VEHICLE_IMU
from services.controller.config import ControllerConfig
from services.controller.controller import Controller


def initial_relative_position(cfg: dict[str, Any]) -> tuple[float, float, float]:
    """xi~0 = xi(0) - xi_G(0) from the configuration (the operator knows where it starts)."""
    deck = cfg["deck"]
    offset = {"x": 0.0, "y": 0.0, "z": deck["z0"]}
    for axis, terms in (("z", deck["vertical"]), (None, deck["lateral"])):
        for term in terms:
            if term["start"] > 0.0 or term["ramp"] > 0.0 or term.get("velocity"):
                continue
            offset[axis or term["axis"]] += term["amplitude"] * math.cos(term["phase"])
    p = cfg["vehicle"]["initial_position"]
    return (p[0] - offset["x"], p[1] - offset["y"], p[2] - offset["z"])


def delay_margin_on(cfg: dict[str, Any]) -> bool:
    """controller.landing.delay_margin: auto is on in real time, off in lockstep."""
    mode = cfg["controller"]["landing"]["delay_margin"]
    if mode == "auto":
        return cfg["run"]["clock"] == "realtime"
    return mode == "on"


def controller_config(cfg: dict[str, Any]) -> ControllerConfig:
    """The controller's config: every schema field from `cfg` (sections.from_config), and the
    run-time fields derived here."""
    xi0 = initial_relative_position(cfg)
    h0 = cfg["controller"]["position"]["h0"] or -xi0[2]
    land_at = cfg["scenario"]["land_at"]
    return from_config(ControllerConfig, cfg, delay_margin=delay_margin_on(cfg), h0=max(h0, 1e-6), xi0=xi0,
                       land_at=land_at if land_at >= 0 else None)


def _v3(t: tuple[float, float, float]) -> m.Vector3:
    return m.Vector3(x=t[0], y=t[1], z=t[2])


def setup(node: ServiceNode) -> None:
    cfg = node.cfg
    ctl = Controller(controller_config(cfg))
    thrust_pub = node.publisher(CONTROL_THRUST)
    status_pub = node.publisher(CONTROLLER_STATUS)
    stop_after = cfg["scenario"]["stop_after_touchdown"]
    state: dict[str, Any] = {"touchdown_ns": None}

    def publish_events(events: Any) -> None:
        for ev in events:
            node.event(ev.code, ev.text, level=ev.level, **ev.data)

    def on_flow(msg: m.OpticalFlow) -> None:
        ctl.on_flow(node.elapsed(), (msg.w.x, msg.w.y, msg.w.z), msg.quality, msg.status,
                    node.model_time(msg.header.stamp))

    def on_imu(msg: m.Imu) -> None:
        a, q = msg.linear_acceleration, msg.orientation
        ctl.on_imu(node.elapsed(), node.model_time(msg.header.stamp), (a.x, a.y, a.z), (q.x, q.y, q.z, q.w))

    def on_deck_info(msg: m.DeckInfo) -> None:
        ctl.set_deck_bound(msg.max_vertical_acceleration, node.elapsed())
        publish_events(ctl.pop_events())

    def on_contact(msg: m.Contact) -> None:
        if msg.in_contact:
            ctl.on_contact(node.elapsed())
            publish_events(ctl.pop_events())

    def on_command(name: str, args: dict[str, str]) -> tuple[bool, str] | None:
        if name == "link":
            return None
        if name == "hover" and str(ctl.phase) == "idle":
            name = "start"
        result = ctl.command(name, args, node.elapsed())
        publish_events(ctl.pop_events())
        return result

    def step() -> None:
        out = ctl.step(node.elapsed())
        st = out.status
        header = m.Header(stamp=node.stamp(), frame_id=frames.WORLD)
        input_stamp = node.stamp_at(out.input_stamp) if out.input_stamp is not None else m.Time()
        q = out.attitude
        thrust_pub.publish(m.ThrustCommand(
            header=header, input_stamp=input_stamp, u=_v3(out.u), thrust=out.thrust,
            attitude=m.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]), yaw=out.yaw))
        status_pub.publish(m.ControllerStatus(
            header=header, input_stamp=input_stamp, phase=st.phase, alarm=st.alarm,
            w_setpoint=_v3(st.w_setpoint), w_measured=_v3(st.w_measured), integral=_v3(st.integral),
            u=_v3(st.u), position_estimate=_v3(st.position_estimate), gamma=st.gamma, kp=st.kp, ki=st.ki,
            k=st.k, omega_star=st.omega_star, k_min=st.k_min, gain_margin=st.gain_margin,
            flow_age=st.flow_age, oscillation_metric=st.oscillation_metric,
            oscillation_detected=st.oscillation_detected))
        publish_events(out.events)
        if st.phase == "touchdown" and state["touchdown_ns"] is None:
            state["touchdown_ns"] = node.now_ns()
        td = state["touchdown_ns"]
        if td is not None and stop_after >= 0 and node.now_ns() - td >= stop_after * 1e9:
            node.request_stop("touchdown")

    # Every input passes the runtime's standard checks first (rig.runtime.validation: NaN/inf, quality
    # outside 0..1, absurd values, future or out-of-order stamps): bad data never reaches the laws.
    node.subscribe(FLOW, on_flow)
    node.subscribe(VEHICLE_IMU, on_imu)  # lazy: the velocity estimate between flow samples
    node.subscribe(DECK_INFO, on_deck_info)
    node.subscribe(VEHICLE_CONTACT, on_contact)
    node.on_command(on_command)
    node.timer("step", step)
    node.on_params(lambda: {"phase": str(ctl.phase), **ctl.gains,
                            "k_min": ctl.gain_condition.k_min, "margin": ctl.gain_condition.margin,
                            "flow_gate": {"accepted": ctl.gate.accepted, "rejected": ctl.gate.rejected,
                                          "deck_exempted": ctl.gate.exempted}})
