"""What a zenoh-python put costs on its own and within a burst, with 0, 1 and 3 remote subscribers.

Why the lockstep node puts a step's publications together at its end (rig.runtime.exec_lockstep, `deferred`): a put
on an idle link wakes Zenoh's transmission path, a put in a burst joins the batch under way.

    .venv/bin/python bench/put_burst.py
"""

from __future__ import annotations

import json
import socket
import statistics
import subprocess
import sys
import time

import zenoh

BURST = 24  # about what the vehicle plant publishes in one lockstep step


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _conf(mode: str, key: str, endpoint: str) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5(key, json.dumps([endpoint]))
    return conf


def subscriber(endpoint: str) -> None:
    with zenoh.open(_conf("peer", "connect/endpoints", endpoint)) as session:
        session.declare_subscriber("bench/put/**", lambda s: s.payload.to_bytes())
        print("ready", flush=True)
        sys.stdin.read()  # until the bench closes our stdin


def run(rounds: int = 300) -> dict[str, float]:
    endpoint = f"tcp/127.0.0.1:{_port()}"
    results: dict[str, float] = {}
    children: list[subprocess.Popen[str]] = []
    with zenoh.open(_conf("router", "listen/endpoints", endpoint)) as session:
        pub = session.declare_publisher("bench/put/imu", congestion_control=zenoh.CongestionControl.BLOCK,
                                        reliability=zenoh.Reliability.RELIABLE)
        payload, att = bytes(300), bytes(30)
        try:
            for n_sub in (0, 1, 3):
                while len(children) < n_sub:
                    child = subprocess.Popen([sys.executable, __file__, "--subscriber", endpoint],
                                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
                    assert child.stdout is not None and child.stdout.readline().strip() == "ready"
                    children.append(child)
                while n_sub and not pub.matching_status.matching:
                    time.sleep(0.01)  # polling a status flag: no blocking wait for it in zenoh-python
                for burst in (1, BURST):
                    per_put = []
                    for _ in range(rounds):
                        t0 = time.perf_counter()
                        for _ in range(burst):
                            pub.put(payload, attachment=att)
                        per_put.append((time.perf_counter() - t0) / burst)
                        time.sleep(0.002)  # idle links between rounds, as between lockstep steps
                    results[f"{n_sub}_subscribers_burst_{burst}_us"] = statistics.median(per_put) * 1e6
        finally:
            for child in children:
                child.communicate("")
    return results


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--subscriber":
        subscriber(sys.argv[2])
        return
    print(json.dumps(run(), indent=2))


if __name__ == "__main__":
    main()
