"""vehicle-plant node: integrates the vehicle (eqs 1-5) and publishes truth, IMU and contact."""

from __future__ import annotations

from typing import Any

from protocol import frames
from protocol import messages as m
from protocol.interface import applies
from protocol.schema_fields import from_config
from protocol.service_api import ServiceNode
from protocol.topics import CONTROL_THRUST, DECK_ODOM, DISTURBANCE_GUST, VEHICLE_CONTACT, VEHICLE_IMU, VEHICLE_ODOM
from services.vehicle_plant.disturbance import Disturbance, DisturbanceParams
from services.vehicle_plant.dynamics import Plant
from services.vehicle_plant.imu import Imu, ImuParams
from services.vehicle_plant.interface import WITH_GUST
from services.vehicle_plant.params import PlantParams

FAILSAFE_THRUST_FRACTION = 0.95


def plant_params(cfg: dict[str, Any]) -> PlantParams:
    return from_config(PlantParams, cfg)


def disturbance_params(cfg: dict[str, Any]) -> DisturbanceParams:
    tau = cfg["vehicle"]["gust_tau"]
    return from_config(DisturbanceParams, cfg, gust_sample_period=min(0.01, tau / 5), seed=cfg["run"]["seed"])


def imu_params(cfg: dict[str, Any]) -> ImuParams:
    return from_config(ImuParams, cfg, seed=cfg["run"]["seed"] + 7)


def plant_from_config(cfg: dict[str, Any], t0: float = 0.0) -> Plant:
    v = cfg["vehicle"]
    return Plant(plant_params(cfg), Disturbance(disturbance_params(cfg)), tuple(v["initial_position"]),
                 tuple(v["initial_velocity"]), v["initial_yaw"], t0=t0)


def setup(node: ServiceNode) -> None:
    cfg = node.cfg
    v = cfg["vehicle"]
    plant = plant_from_config(cfg, node.elapsed())
    imu = Imu(imu_params(cfg))
    odom_pub = node.publisher(VEHICLE_ODOM)
    imu_pub = node.publisher(VEHICLE_IMU)
    contact_pub = node.publisher(VEHICLE_CONTACT)
    timeout = v["command_timeout"]
    imu_interval = 1.0 / v["imu_rate_hz"]
    state: dict[str, Any] = {"last_cmd_ns": None, "failsafe": False, "commands": 0, "gusts": 0}

    def advance() -> Any:
        t = node.elapsed()
        last = state["last_cmd_ns"]
        if (
            timeout > 0
            and last is not None
            and not state["failsafe"]
            and node.now_ns() - last > timeout * 1e9
        ):
            fail_t = (last - node.epoch_ns) / 1e9 + timeout
            plant.set_command(
                (0.0, 0.0, FAILSAFE_THRUST_FRACTION * v["mass"] * v["gravity"]), plant.command.yaw, fail_t
            )
            state["failsafe"] = True
            node.event(
                "plant.command_timeout",
                f"no thrust command for {timeout} s: levelling and descending slowly",
                level=30,
            )
        st = plant.advance_to(t)
        for ev in plant.pop_contact_events():
            rv = ev.relative_velocity
            contact_pub.publish(
                m.Contact(
                    header=m.Header(stamp=node.stamp_at(ev.time), frame_id=frames.WORLD),
                    in_contact=ev.in_contact,
                    height=ev.height,
                    relative_velocity=m.Vector3(x=rv[0], y=rv[1], z=rv[2]),
                )
            )
            node.event(
                ev.kind,
                f"{ev.kind} at t = {ev.time:.3f} s, relative velocity "
                f"({rv[0]:.3f}, {rv[1]:.3f}, {rv[2]:.3f}) m/s",
                vz=rv[2],
            )
        return st

    def on_thrust(msg: m.ThrustCommand) -> None:
        st = advance()
        del st
        state["last_cmd_ns"] = node.now_ns()
        state["failsafe"] = False
        state["commands"] += 1
        plant.set_command((msg.u.x, msg.u.y, msg.u.z), msg.yaw, node.elapsed())

    def on_gust(msg: m.WrenchStamped) -> None:
        advance()
        f = msg.wrench.force
        plant.set_external_force(f.x, f.y, f.z, node.elapsed())
        state["gusts"] += 1

    def on_deck(msg: m.Odometry) -> None:
        p, tw = msg.pose.pose.position, msg.twist.twist.linear
        plant.set_deck(node.model_time(msg.header.stamp), p.z, tw.z, p.x, p.y, tw.x, tw.y)

    def publish_odom() -> None:
        st = advance()
        p, vel, q, w = st.position, st.velocity, st.quaternion, st.omega
        odom_pub.publish(
            m.Odometry(
                header=m.Header(stamp=node.stamp(), frame_id=frames.WORLD),
                child_frame_id=frames.BODY,
                pose=m.PoseWithCovariance(
                    pose=m.Pose(
                        position=m.Point(x=p[0], y=p[1], z=p[2]),
                        orientation=m.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
                    )
                ),
                twist=m.TwistWithCovariance(
                    twist=m.Twist(
                        linear=m.Vector3(x=vel[0], y=vel[1], z=vel[2]),
                        angular=m.Vector3(x=w[0], y=w[1], z=w[2]),
                    )
                ),
            )
        )

    def publish_imu() -> None:
        st = advance()
        sample = imu.sample(st.omega, plant.sampled_specific_force(imu_interval))
        q, g, a = st.quaternion, sample.gyro, sample.accel
        imu_pub.publish(
            m.Imu(
                header=m.Header(stamp=node.stamp(), frame_id=frames.BODY),
                orientation=m.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
                angular_velocity=m.Vector3(x=g[0], y=g[1], z=g[2]),
                linear_acceleration=m.Vector3(x=a[0], y=a[1], z=a[2]),
            )
        )

    # The runtime's standard checks (rig.runtime.validation) refuse NaN/inf, |u| above validation.thrust_margin
    # times the thrust limits, non-unit attitudes and future or out-of-order stamps before on_thrust.
    node.subscribe(CONTROL_THRUST, on_thrust)
    node.subscribe(DECK_ODOM, on_deck)
    gusty = applies(WITH_GUST, cfg)  # the gust input's `when`: only with the wind-gust service
    if gusty:
        node.subscribe(DISTURBANCE_GUST, on_gust)
    node.timer("odom", publish_odom)
    node.timer("imu", publish_imu)
    node.on_params(
        lambda: {
            "model": v["model"],
            "commands": state["commands"],
            "in_contact": plant.in_contact,
            "failsafe": state["failsafe"],
            **({"gusts": state["gusts"], "external_force": list(plant.external_force)} if gusty else {}),
        }
    )
