"""camera-renderer's declared interface (protocol.interface)."""

from protocol.interface import Input, Output, Sched, ServiceInterface, Timer
from protocol.topics import CAMERA_IMAGE, CAMERA_INFO, DECK_ODOM, VEHICLE_ODOM

INTERFACE = ServiceInterface(
    name="camera-renderer",
    node="services.camera_renderer.node",
    summary="The downward camera (30 deg aperture, defocus) over the textured deck, at the exposure pose.",
    inputs=(Input(VEHICLE_ODOM, note="the camera pose (extrapolated to the exposure time)"),
            Input(DECK_ODOM, note="the deck pose")),
    outputs=(Output(CAMERA_INFO, rate="camera.rate_hz", stamp="exposure time; `camera_optical`",
                    note="K (pixel centres at integers), D, size; published just before its image, same stamp"),
             Output(CAMERA_IMAGE, rate="camera.rate_hz", stamp="exposure time; `camera_optical`",
                    note="`mono8`, `camera.width` x `camera.height`, `step` = width")),
    timers=(Timer("render", "camera.rate_hz"),),
    config=("camera",),
    lockstep=30,
    stop_rank=30,
    standby_rank=40,
    sched=Sched("fifo", 50, -4, True),
    needed=lambda cfg: cfg["flow"]["mode"] == "vision",
    needed_doc="flow.mode = vision",
)
