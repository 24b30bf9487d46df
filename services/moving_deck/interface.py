"""moving-deck's declared interface (protocol.interface)."""

from protocol.interface import Output, Sched, ServiceInterface, Timer
from protocol.topics import DECK_INFO, DECK_ODOM

INTERFACE = ServiceInterface(
    name="moving-deck",
    node="services.moving_deck.node",
    summary="The landing deck's sea-state motion z_G(t) (eq 22) and lateral motion, with its bounds.",
    outputs=(Output(DECK_ODOM, rate="deck.rate_hz", stamp="sample time; `world_ned -> deck_frd`",
                    note="`pose.position.z` = deck height z_G (eq 22); `twist.linear` = deck velocity, world"),
             Output(DECK_INFO, rate="1", stamp="`world_ned`",
                    note="bounds of the motion: `max_vertical_acceleration` feeds the gain condition eq 26")),
    timers=(Timer("odom", "deck.rate_hz"), Timer("info", 1.0, "the bounds, once a second")),
    config=("deck",),
    lockstep=10,
    stop_rank=50,
    standby_rank=50,
    sched=Sched("fifo", 45, -4, True),
)
