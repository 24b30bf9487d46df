"""ground-station's declared interface (protocol.interface)."""

from protocol.interface import Input, Sched, ServiceInterface
from protocol.topics import (
    CAMERA_IMAGE,
    CAMERA_INFO,
    COMMAND_RESULT,
    CONTROLLER_STATUS,
    DECK_ODOM,
    EVENTS,
    FLOW_TRACKS,
    VEHICLE_ODOM,
)

INTERFACE = ServiceInterface(
    name="ground-station",
    node="services.ground_station.node",
    summary="The live Rerun view and ground.rrd; not stepped in lockstep (it runs on the wall clock).",
    inputs=tuple(Input(k) for k in (DECK_ODOM, VEHICLE_ODOM, CAMERA_INFO, CAMERA_IMAGE, FLOW_TRACKS,
                                    CONTROLLER_STATUS, EVENTS, COMMAND_RESULT)),
    config=("ground",),
    stop_rank=60,
    standby_rank=70,
    sched=Sched("other", 1, 5, False),
)
