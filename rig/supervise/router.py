"""`rig router [--config FILE] [--listen ENDPOINT]`: a Zenoh router from the zenoh Python package.

No zenohd package can be installed everywhere the rig runs, so the rig ships its own router: a
session opened in mode "router" routes between every client and peer that connects to it, with the
TLS, user/password and access-control settings of its JSON5 config (deploy/zenoh/router.json5).
It runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import json
import signal
import sys
import threading

import zenoh


def router_config(path: str | None, listen: list[str]) -> zenoh.Config:
    conf = zenoh.Config.from_file(path) if path else zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    elif not path:
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/0.0.0.0:7447"]))
    if not path:
        conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def run_router(path: str | None, listen: list[str]) -> int:
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        conf = router_config(path, listen)
        session = zenoh.open(conf)
    except (zenoh.ZError, OSError, ValueError) as exc:
        print(f"rig router: {exc}", file=sys.stderr)
        return 2
    try:
        endpoints = json.loads(conf.get_json("listen/endpoints"))
        print(f"rig router {session.info.zid()} listening on {', '.join(map(str, endpoints))}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0
