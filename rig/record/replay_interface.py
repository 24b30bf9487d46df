"""The replay node's declared interface (protocol.interface): recorded messages at their times."""

from protocol.interface import ANY_TOPIC, Output, ServiceInterface, Timer

INTERFACE = ServiceInterface(
    name="replay",
    node="rig.record.replay",
    summary="Re-publishes a recording's messages at their recorded times (`rig replay`), in place of the "
            "services it stands in for.",
    outputs=(Output(ANY_TOPIC, note="the recorded topics of the services it replaces"),),
    timers=(Timer("schedule", 0.0, "the recorded times"),),
    config=("replay",),
    lockstep=0,
    stop_rank=5,
    standby_rank=90,
    needed=lambda cfg: bool(cfg["replay"]["file"]),
    needed_doc="replay.file set (`rig replay`)",
    replaceable=False,
)
