"""flow-estimator's declared interface (protocol.interface)."""

from protocol.interface import Input, Output, Sched, ServiceInterface, Timer
from protocol.topics import CAMERA_IMAGE, CAMERA_INFO, DECK_ODOM, FLOW, FLOW_TRACKS, VEHICLE_IMU, VEHICLE_ODOM

VISION = ("flow.mode", "vision")
ORACLE = ("flow.mode", "oracle")

INTERFACE = ServiceInterface(
    name="flow-estimator",
    node="services.flow_estimator.node",
    summary="The average optical flow w (eqs 6-7): pyramidal Lucas-Kanade with gyro derotation, or an oracle.",
    inputs=(Input(CAMERA_IMAGE, reactive=True, validation="standard+own", when=VISION, rate="reactive",
                  note="one flow per frame pair"),
            Input(CAMERA_INFO, validation="standard+own", when=VISION, note="intrinsics (rebuilt when they change)"),
            Input(VEHICLE_IMU, when=VISION, rate="≥ camera rate",
                  note="gyro over the frame interval (derotation), orientation at the exposure (world rotation)"),
            Input(VEHICLE_ODOM, when=ORACLE, note="ground truth plus noise (eqs 7, 23)"),
            Input(DECK_ODOM, when=ORACLE, note="ground truth")),
    outputs=(Output(FLOW, rate="per frame pair", stamp="newer frame's exposure; `world_ned`",
                    note="w = (v - v_deck) / h (eq 6), `w_body`, `stamp_prev`, `status` OK / DEGRADED / FAILED, "
                         "`quality`, `source`; oracle mode: at `flow.rate_hz`"),
             Output(FLOW_TRACKS, when=VISION, rate="per frame pair", stamp="same stamp; `camera_optical`",
                    note="display only")),
    timers=(Timer("oracle", "flow.rate_hz", "oracle mode"),),
    config=("flow",),
    lockstep=40,
    stop_rank=20,
    standby_rank=30,
    sched=Sched("fifo", 60, -6, True),
)
