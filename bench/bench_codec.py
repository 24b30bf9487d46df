"""Codec benchmark: encode + decode per message type, protocol.codec vs mcap_ros2.

Run: .venv/bin/python bench/bench_codec.py. Importable: run() returns the numbers.
mcap_ros2's side is its serializer (serialize_dynamic) plus its decoder (generate_dynamic, what
its DecoderFactory uses), both built from our schema texts. Both sides are timed alternately in
the same run; each figure is the median of the repeats.
"""

from __future__ import annotations

import math
import platform
import statistics
import sys
import timeit
from collections.abc import Callable
from typing import Any

from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from protocol.codec import decoder, encoder
from protocol.definitions import FIXED, all_types, schema_text
from protocol.messages import Header, Image, Imu, Quaternion, Time, Vector3, message_class

GOALS_US = {"sensor_msgs/msg/Imu": 10.0, "sensor_msgs/msg/Image": 30.0}


def typical(cls: type, seed: int = 1) -> Any:
    """An instance with every field set: short strings, 3-element sequences."""
    values: dict[str, Any] = {}
    for i, fd in enumerate(cls.__msgdef__.fields):
        k = seed + i

        def scalar(j: int, fd: Any = fd) -> Any:
            if fd.is_message:
                return typical(cls.__msgdeps__[fd.type], j)
            if fd.type == "string":
                return f"name_{j}"[: fd.string_bound]
            if fd.type == "bool":
                return bool(j % 2)
            return j + 0.25 if fd.type.startswith("float") else j % 100

        if fd.array is None:
            values[fd.name] = scalar(k)
        elif fd.is_bytes:
            values[fd.name] = bytes(range(fd.size or 16))
        else:
            items = [scalar(k + j) for j in range(fd.size if fd.array == FIXED else 3)]
            values[fd.name] = tuple(items) if fd.array == FIXED else items
    return cls(**values)


def samples() -> dict[str, Any]:
    out = {name: typical(message_class(name)) for name in all_types()}
    out["sensor_msgs/msg/Imu"] = Imu(
        header=Header(Time(1_700_000_000, 123_456_789), "body_frd"),
        orientation=Quaternion(0.01, -0.02, 0.7, 0.71),
        orientation_covariance=(0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01),
        angular_velocity=Vector3(0.001, -0.002, 0.003),
        angular_velocity_covariance=(1e-4, 0, 0, 0, 1e-4, 0, 0, 0, 1e-4),
        linear_acceleration=Vector3(0.1, -0.05, -9.81),
        linear_acceleration_covariance=(1e-2, 0, 0, 0, 1e-2, 0, 0, 0, 1e-2),
    )
    out["sensor_msgs/msg/Image"] = Image(
        header=Header(Time(1_700_000_000, 5_000_000), "camera_optical"),
        height=240, width=320, encoding="mono8", is_bigendian=0, step=320,
        data=bytes(i * 7 % 256 for i in range(320 * 240)),
    )
    return out


def _number_for(fn: Callable[[], Any], budget_s: float) -> int:
    per_call = timeit.timeit(fn, number=3) / 3
    return max(1, int(budget_s / max(per_call, 1e-9)))


def _medians(fns: dict[str, Callable[[], Any]], repeat: int, budget_s: float) -> dict[str, float]:
    """Median µs per call of each function, the functions timed alternately."""
    numbers = {key: _number_for(fn, budget_s) for key, fn in fns.items()}
    times: dict[str, list[float]] = {key: [] for key in fns}
    for _ in range(repeat):
        for key, fn in fns.items():
            times[key].append(timeit.timeit(fn, number=numbers[key]) / numbers[key] * 1e6)
    return {key: statistics.median(values) for key, values in times.items()}


def bench_type(name: str, msg: Any, repeat: int = 7, budget_s: float = 0.01) -> dict[str, float]:
    cls = type(msg)
    enc, dec = encoder(cls), decoder(cls)
    schema = schema_text(name)
    mcap_enc = serialize_dynamic(name, schema)[name]
    mcap_dec = generate_dynamic(name, schema)[name]
    data = enc(msg)
    if mcap_enc(msg) != data:
        raise AssertionError(f"{name}: payloads differ from mcap_ros2's")
    t = _medians(
        {
            "encode": lambda: enc(msg),
            "decode": lambda: dec(data),
            "ours": lambda: dec(enc(msg)),
            "mcap": lambda: mcap_dec(mcap_enc(msg)),
        },
        repeat,
        budget_s,
    )
    return {
        "bytes": len(data),
        "encode_us": t["encode"],
        "decode_us": t["decode"],
        "ours_us": t["ours"],
        "mcap_ros2_us": t["mcap"],
        "speedup": t["mcap"] / t["ours"],
    }


def run(repeat: int = 7, budget_s: float = 0.02) -> dict[str, Any]:
    """{"types": {type: numbers}, "goals": {type: {...}}, "environment": {...}}; times in µs."""
    types = {name: bench_type(name, msg, repeat, budget_s) for name, msg in samples().items()}
    goals = {
        name: {
            "what": "encode+decode, 320x240 mono8" if name.endswith("Image") else "encode+decode",
            "us": types[name]["ours_us"],
            "limit_us": limit,
            "ok": types[name]["ours_us"] <= limit,
        }
        for name, limit in GOALS_US.items()
    }
    environment = {
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "machine": platform.machine(),
        "processor": platform.processor(),
        "repeat": repeat,
    }
    return {"types": types, "goals": goals, "environment": environment}


def format_table(results: dict[str, Any]) -> str:
    head = f"{'type':36} {'bytes':>7} {'enc':>7} {'dec':>7} {'ours':>8} {'mcap_ros2':>10} {'speedup':>8}"
    lines = [head, "-" * len(head)]
    for name, r in results["types"].items():
        lines.append(
            f"{name:36} {r['bytes']:7d} {r['encode_us']:7.2f} {r['decode_us']:7.2f} {r['ours_us']:8.2f} "
            f"{r['mcap_ros2_us']:10.2f} {r['speedup']:7.1f}x"
        )
    lines.append("")
    lines.append("times: median µs per call; ours = encode+decode; mcap_ros2 = serialize_dynamic + generate_dynamic")
    for name, goal in results["goals"].items():
        verdict = "OK" if goal["ok"] else "MISSED"
        lines.append(f"goal {name} ({goal['what']}): {goal['us']:.2f} µs <= {goal['limit_us']:g} µs  {verdict}")
    return "\n".join(lines)


def main() -> int:
    results = run()
    print(format_table(results))
    return 0 if all(g["ok"] and math.isfinite(g["us"]) for g in results["goals"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
