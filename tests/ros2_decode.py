"""Run by the ROS 2 venv's python (make ros2-env), not by the project's: decodes CDR payloads with
rclpy's own deserializer (rmw_fastrtps through rosidl_typesupport_c) into the generated message
classes, and prints them as plain JSON (field name -> value, bytes as hex) with rclpy's serialization
of the decoded message, for tests/test_ros2_colcon.py.

stdin: [{"type": "rig_msgs/msg/OpticalFlow", "cdr": "<hex>"}, ...]
stdout: [{"message": {...}, "cdr": "<hex>"} or {"error": "..."}, ...]
"""

from __future__ import annotations

import array
import importlib
import json
import sys
from typing import Any

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message


def message_class(type_name: str) -> Any:
    package, kind, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


def plain(value: Any) -> Any:
    if hasattr(value, "get_fields_and_field_types"):
        return {name: plain(getattr(value, name)) for name in value.get_fields_and_field_types()}
    if isinstance(value, (bytes, bytearray)):
        return value.hex()
    if isinstance(value, array.array):
        return value.tobytes().hex() if value.typecode == "B" else value.tolist()
    if isinstance(value, np.ndarray):
        return value.tobytes().hex() if value.dtype == np.uint8 else value.tolist()
    if isinstance(value, list) and value and all(isinstance(v, bytes) for v in value):
        return b"".join(value).hex()  # byte[] fields: a list of 1-byte bytes
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def decode(request: dict[str, str]) -> dict[str, Any]:
    try:
        msg = deserialize_message(bytes.fromhex(request["cdr"]), message_class(request["type"]))
    except Exception as exc:  # rclpy's RMWError for a payload the type does not fit, reported per payload
        return {"error": f"{type(exc).__name__}: {exc}"}
    return {"message": plain(msg), "cdr": serialize_message(msg).hex()}


def main() -> None:
    json.dump([decode(r) for r in json.load(sys.stdin)], sys.stdout)


if __name__ == "__main__":
    main()
