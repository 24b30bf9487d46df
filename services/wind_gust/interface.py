"""wind-gust's declared interface (protocol.interface)."""

from protocol.config_keys import F, S, V
from protocol.interface import Output, Sched, ServiceInterface, Timer
from protocol.topics import DISTURBANCE_GUST

# The wind_gust config section, owned by this service (its typed form: gust.GustParams).
CONFIG = {
    "mode": S("one_minus_cosine", "Gust of the optional wind-gust service (services.wind-gust.enabled): "
                  "one_minus_cosine: the force rises as force (1 - cos(pi (t - start) / rise_time)) / 2, then "
                  "holds (a constant Delta, as Theorem 3.1 assumes); dryden: the same plus Dryden turbulence.",
                  ("one_minus_cosine", "dryden")),
    "force": V((0.5, 0.0, 0.0), "Force held after the rise (N, world NED), added to the plant's Delta."),
    "start": F(1.0, "Sim time the rise begins (s).", min=0.0),
    "rise_time": F(1.0, "Duration of the 1-cosine rise (s).", min=1e-3),
    "intensity": F(0.2, "Dryden: stationary standard deviation of the turbulence force per axis (N).",
                   min=0.0),
    "length_scale": F(10.0, "Dryden: turbulence length scale L (m); time constant L / airspeed.", min=1e-3),
    "airspeed": F(5.0, "Dryden: airspeed V (m/s) that turns L into the time constant L / V.", min=1e-3),
    "rate_hz": F(50.0, "Rate of rig/disturbance/gust (Hz), also the Dryden sample rate.", min=1.0),
}

INTERFACE = ServiceInterface(
    name="wind-gust",
    node="services.wind_gust.node",
    summary="Optional wind gust: a 1-cosine force held after its rise (a constant Delta, as Theorem 3.1 "
            "assumes), or with Dryden turbulence, that the vehicle plant adds to Delta (eq 2).",
    outputs=(Output(DISTURBANCE_GUST, rate="wind_gust.rate_hz", stamp="sample time; `world_ned`",
                    note="`wrench.force` (N, world NED), `wrench.torque` zero"),),
    timers=(Timer("gust", "wind_gust.rate_hz"),),
    config=("wind_gust",),
    config_schema={"wind_gust": CONFIG},
    lockstep=15,  # a source, like the deck: before the plant (20) that reads it
    stop_rank=50,
    standby_rank=50,
    enabled=False,
    sched=Sched("fifo", 45, -4, True),
)
