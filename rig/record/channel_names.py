"""MCAP channel names of the rig's recordings: the ROS 2 topic names ("/rig/vehicle/odom", as rosbag2
records them), so that `ros2 bag play --topics /rig/flow` and Foxglove name them as on the live
graph. Readers take the rig key back; recordings made before the channels had the '/' read the same.
"""

from __future__ import annotations

from collections.abc import Iterable


def channel_name(key: str) -> str:
    """The channel of a rig key ("rig/flow" -> "/rig/flow")."""
    return key if key.startswith("/") else "/" + key


def channel_key(topic: str) -> str:
    """The rig key of a channel ("/rig/flow" -> "rig/flow"; an older recording's "rig/flow" as it is)."""
    return topic[1:] if topic.startswith("/") else topic


def channel_filter(keys: Iterable[str]) -> list[str]:
    """The channel names to read for `keys`, in both spellings (recordings old and new)."""
    out: list[str] = []
    for k in keys:
        out += [channel_name(k), channel_key(k)]
    return out
