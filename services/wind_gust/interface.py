"""wind-gust's declared interface (protocol.interface)."""

from protocol.interface import Output, Sched, ServiceInterface, Timer
from protocol.topics import DISTURBANCE_GUST

INTERFACE = ServiceInterface(
    name="wind-gust",
    node="services.wind_gust.node",
    summary="Optional wind gust: a 1-cosine force held after its rise (a constant Delta, as Theorem 3.1 "
            "assumes), or with Dryden turbulence, that the vehicle plant adds to Delta (eq 2).",
    outputs=(Output(DISTURBANCE_GUST, rate="wind_gust.rate_hz", stamp="sample time; `world_ned`",
                    note="`wrench.force` (N, world NED), `wrench.torque` zero"),),
    timers=(Timer("gust", "wind_gust.rate_hz"),),
    config=("wind_gust",),
    lockstep=15,  # a source, like the deck: before the plant (20) that reads it
    stop_rank=50,
    standby_rank=50,
    enabled=False,
    sched=Sched("fifo", 45, -4, True),
)
