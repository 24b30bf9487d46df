"""The recorder's declared interface (protocol.interface): every topic, undecoded, into rig.mcap."""

from protocol.interface import ANY_TOPIC, Input, Sched, ServiceInterface, Timer

INTERFACE = ServiceInterface(
    name="recorder",
    node="rig.record.recorder",
    summary="Every topic with its schema into rig.mcap (chunks bounded in time); payloads that do not decode "
            "go to rig/rejected.",
    inputs=(Input(ANY_TOPIC, validation="none", raw=True, note="undecoded, from the bus"),),
    timers=(Timer("tick", 10.0, "chunk time bound, heap upkeep"),),
    config=("recorder",),
    start_stage=0,
    stop_rank=90,
    standby_rank=60,
    sched=Sched("fifo", 20, -2, False),
    replaceable=False,
)
