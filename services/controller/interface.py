"""controller's declared interface (protocol.interface)."""

from protocol.interface import Input, Output, Sched, ServiceInterface, Timer
from protocol.topics import CONTROL_THRUST, CONTROLLER_STATUS, DECK_INFO, FLOW, VEHICLE_CONTACT, VEHICLE_IMU

INTERFACE = ServiceInterface(
    name="controller",
    node="services.controller.node",
    summary="Hover PI (eq 8), landing (eq 25) under the gain condition (eq 26), position estimate (eq 34), "
            "phases and failsafes.",
    inputs=(Input(FLOW, rate="≥ 1 per `controller.failsafe.stale_periods` periods",
                  note="DEGRADED is used, FAILED or quality < `min_quality` is not"),
            Input(VEHICLE_IMU, rate="≥ 1 per `controller.failsafe.imu_timeout` (240 Hz)",
                  stamp="exposure-comparable stamps; body FRD, orientation body -> world",
                  note="velocity estimate of the land failsafe and the flow gate; without it the thrust model "
                       "stands in"),
            Input(DECK_INFO, note="gain condition eq 26"),
            Input(VEHICLE_CONTACT, rate="event", note="touchdown phase, end of run")),
    outputs=(Output(CONTROL_THRUST, rate="controller.rate_hz", stamp="step time; `world_ned`"),
             Output(CONTROLLER_STATUS, rate="controller.rate_hz", stamp="step time")),
    timers=(Timer("step", "controller.rate_hz", "the outer loop (the paper's 15 Hz)"),),
    config=("controller", "scenario"),
    lockstep=50,
    start_stage=2,
    stop_rank=10,
    standby_rank=20,
    sched=Sched("fifo", 70, -8, True),
)
