"""ground-station's declared interface (protocol.interface)."""

from protocol.interface import Input, Sched, ServiceInterface
from services.ground_station.timelines import KEYS

INTERFACE = ServiceInterface(
    name="ground-station",
    node="services.ground_station.node",
    summary="The live Rerun view and ground.rrd; not stepped in lockstep (it runs on the wall clock).",
    inputs=tuple(Input(k) for k in KEYS),  # what it draws
    config=("ground",),
    stop_rank=60,
    standby_rank=70,
    sched=Sched("other", 1, 5, False),
)
