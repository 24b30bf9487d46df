"""vehicle-plant's declared interface (protocol.interface)."""

from protocol.interface import Input, Output, Sched, ServiceInterface, Timer
from protocol.topics import CONTROL_THRUST, DECK_ODOM, DISTURBANCE_GUST, VEHICLE_CONTACT, VEHICLE_IMU, VEHICLE_ODOM

WITH_GUST = ("services.wind-gust.enabled", True)

INTERFACE = ServiceInterface(
    name="vehicle-plant",
    node="services.vehicle_plant.node",
    summary="The VTOL's rigid body (eqs 1-5) with its inner attitude loop, disturbance Delta, IMU and deck contact.",
    inputs=(Input(CONTROL_THRUST, rate="controller rate",
                  note="`u` (N, world NED), `thrust` = \\|u\\|, `attitude` R_d (yaw held); held for "
                       "`vehicle.command_timeout`, then the flight controller's own failsafe"),
            Input(DECK_ODOM, note="ground contact (simulation only)"),
            Input(DISTURBANCE_GUST, when=WITH_GUST, rate="wind_gust.rate_hz",
                  note="`wrench.force` added to Delta from its delivery on, held until the next")),
    outputs=(Output(VEHICLE_IMU, rate="vehicle.imu_rate_hz", stamp="sample time; `body_frd`",
                    note="gyro (rad/s), specific force (m/s², z = -g at rest; the sample after a touchdown "
                         "carries its impact), orientation body -> NED"),
             Output(VEHICLE_CONTACT, rate="event", stamp="contact time; `world_ned`",
                    note="`in_contact`, `height`, `relative_velocity` (z > 0 descending)"),
             Output(VEHICLE_ODOM, rate="vehicle.odom_rate_hz", stamp="`world_ned -> body_frd`",
                    note="ground truth: a real vehicle has none (only the camera renderer, the oracle flow, the "
                         "summary and the ground station's truth plots use it)")),
    timers=(Timer("odom", "vehicle.odom_rate_hz"), Timer("imu", "vehicle.imu_rate_hz")),
    config=("vehicle",),
    lockstep=20,
    stop_rank=40,
    standby_rank=10,
    sched=Sched("fifo", 80, -10, True),
)
