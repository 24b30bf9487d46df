"""A foreign Zenoh peer for the multi-host test: `python -m tests.netns_foreign ZENOH_CONFIG ENDPOINT [SECONDS]`.

Authenticated with the "foreign" certificate and user (an observer: deploy/zenoh/router.json5 lets
it watch and post events, not command), it waits for the vehicle plant, publishes thrust commands
on rig/control/thrust at 50 Hz for a few seconds (zero thrust: they would drop the vehicle), posts
one event on rig/events (which it may: the positive control that it is connected), then asks the
plant for its counters and prints one JSON line: how many thrust commands the plant received from
whom, and how many this peer sent.
"""

from __future__ import annotations

import json
import sys
import time

import zenoh

from protocol import codec, frames
from protocol import messages as m
from protocol.stamps import to_time
from rig.runtime import wire
from rig.runtime.ros2_graph import zenoh_key

SRC = "intruder"


def _plant_thrust_stats(session: zenoh.Session) -> dict | None:
    for reply in session.get("rig/param/vehicle-plant", timeout=5.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())["stats"].get("rig/control/thrust")
    return None


def main(config: str, endpoint: str, seconds: float = 3.0) -> int:
    conf = zenoh.Config.from_file(config)
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", "-1")
    with zenoh.open(conf) as session:
        deadline = time.monotonic() + 60.0
        while not [r for r in session.liveliness().get("rig/alive/vehicle-plant", timeout=1.0) if r.ok]:
            if time.monotonic() > deadline:
                print(json.dumps({"error": "vehicle-plant never alive"}), flush=True)
                return 1
        # The supervisor starts the controller last: wait until the plant counts its commands.
        while not _plant_thrust_stats(session):
            if time.monotonic() > deadline:
                print(json.dumps({"error": "the plant never received the controller's commands"}), flush=True)
                return 1
            time.sleep(0.2)  # polling the plant's counters: there is no event to wait on
        pub = session.declare_publisher(zenoh_key("rig/control/thrust"))
        sent = 0
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            now = time.time_ns()
            cmd = m.ThrustCommand(header=m.Header(stamp=to_time(now), frame_id=frames.WORLD),
                                  input_stamp=to_time(now), u=m.Vector3(x=0.0, y=0.0, z=0.0), thrust=0.0,
                                  attitude=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0), yaw=0.0)
            sent += 1
            pub.put(codec.encode(cmd), attachment=wire.attach(SRC, "rig/control/thrust", sent, now))
            time.sleep(0.02)  # the intruder's 50 Hz command rate
        now = time.time_ns()
        ev = m.Event(header=m.Header(stamp=to_time(now)), source="intruder", level=30, code="foreign.probe",
                     text=f"sent {sent} thrust commands")
        session.put(zenoh_key("rig/events"), codec.encode(ev), attachment=wire.attach(SRC, "rig/events", 1, now))
        stats = _plant_thrust_stats(session)
        print(json.dumps({"sent": sent, "plant_thrust_stats": stats}), flush=True)
    return 0 if stats is not None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2], float(sys.argv[3]) if len(sys.argv) > 3 else 3.0))
