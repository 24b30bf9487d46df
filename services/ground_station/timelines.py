"""What the ground station's node needs before Rerun is imported: its timelines and its topics."""

from __future__ import annotations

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

SIM_TIME = "sim_time"  # scenario time (s) from the header stamps
WALL_TIME = "wall_time"  # Unix time at which the ground station received the message

# What it draws (and so subscribes to).
KEYS = (DECK_ODOM, VEHICLE_ODOM, CAMERA_INFO, CAMERA_IMAGE, FLOW_TRACKS, CONTROLLER_STATUS, EVENTS, COMMAND_RESULT)
