"""A flood on a topic cannot starve a node: real processes on loopback Zenoh (bench/flood.py's roles).

A client puts 2,000 payloads of each kind on rig/flow as fast as it can (random bytes, empty, truncated
CDR, huge string lengths, NaN bodies, valid-looking foreign messages with current stamps), one
publisher name per kind, while the flow estimator's stand-in publishes at 30 Hz and the subscriber
runs a 15 Hz timer. Behaviour only (counts, reasons), no timing bound: bench/flood.py measures the delay.
A recorder in the test process records the flood; every typed message decodes with mcap_ros2 and
rosbags, the undecodable payloads are in rig/rejected.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zenoh

from protocol import codec
from protocol import messages as m
from rig.config import defaults
from rig.record.recorder import McapRecorder
from rig.runtime import wire
from rig.runtime.ros2_graph import Graph, KeyMap, rig_key, zenoh_keys
from rig.runtime.transport import zenoh_config
from tests.conftest import ROOT, endpoint
from tests.test_recorder_rejected import decode_all, read_file_order

BENCH = ROOT / "bench" / "flood.py"
PER_KIND = 2000
KINDS = ("random", "empty", "truncated", "huge-string", "nan", "foreign")
# What each kind may be refused for: its own reason, or `flood` (dropped unread, over its budget).
# Random bytes and empty payloads are refused on the receiving thread, unread: never `flood`.
ALLOWED = {"random": {"decode"}, "empty": {"decode"}, "truncated": {"decode", "flood"},
           "huge-string": {"decode", "flood"}, "nan": {"non-finite", "flood"},
           "foreign": {"foreign", "flood", "out-of-order"}}
# The reasons at least some of each kind get (valid foreign flow is older than the genuine stream's last
# stamp by the time it leaves its queue, or newer and refused because the genuine publisher is alive).
OWN_REASONS = {"random": {"decode"}, "empty": {"decode"}, "truncated": {"decode"}, "huge-string": {"decode"},
               "nan": {"non-finite"}, "foreign": {"foreign", "out-of-order"}}


def child(role: str, ep: str, *args: str) -> subprocess.Popen[str]:
    p = subprocess.Popen([sys.executable, str(BENCH), "--role", role, ep, *args], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout is not None and p.stdout.readline().strip() == "ready"
    return p


def finish(p: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = p.communicate("", timeout=60)
    return json.loads(out.strip().splitlines()[-1])


def params(session: zenoh.Session) -> dict[str, Any]:
    for r in session.get("rig/param/controller", timeout=5.0):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    raise AssertionError("the subscriber did not answer rig/param/controller")


def wait_for(session: zenoh.Session, cond: Any, timeout: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        p = params(session)
        if cond(p):
            return p
        assert time.monotonic() < deadline, p
        time.sleep(0.1)  # polling the node's counters until the condition holds (bounded by the deadline)


def test_a_flood_does_not_starve_the_genuine_stream_nor_the_timers(tmp_path: Path) -> None:
    ep = endpoint()
    cfg = defaults()
    cfg["run"]["clock"] = "realtime"
    cfg["zenoh"]["endpoint"] = ep
    rec = McapRecorder(tmp_path / "rig.mcap", cfg)
    with zenoh.open(zenoh_config(cfg, listen=True)) as session:
        _graph = Graph(session, KeyMap(0))  # the names of the publishers the recorder writes down, as a bus learns them
        for zkey in zenoh_keys("rig/**"):
            session.declare_subscriber(
                zkey, lambda s: rec.write(rig_key(str(s.key_expr)), s.payload.to_bytes(),
                                          s.attachment.to_bytes() if s.attachment is not None else None,
                                          time.time_ns()))
        sub = child("sub", ep)
        pub = child("pub", ep)
        try:
            wait_for(session, lambda p: p["params"]["genuine"] >= 10)
            before = params(session)["params"]
            t0 = time.time_ns()
            flood = child("flood", ep, "--count", str(PER_KIND))
            assert flood.stdout is not None
            sent = json.loads(flood.stdout.readline())["sent"]
            t1 = time.time_ns()
            # The genuine stream kept going during the flood and after it.
            during = params(session)["params"]
            wait_for(session, lambda p: p["params"]["genuine"] >= during["genuine"] + 10)
        finally:
            res_pub = finish(pub)
            if "flood" in locals():
                flood.communicate("", timeout=60)
        # Every genuine message published reaches the callback (none lost or refused), then stop.
        wait_for(session, lambda p: p["params"]["genuine"] >= len(res_pub["sent"]))
        res = finish(sub)
    rec.close()
    assert sent == dict.fromkeys(KINDS, PER_KIND)
    assert len(res["genuine"]) == len(res_pub["sent"]) >= before["genuine"] + 10
    assert res["foreign_delivered"] == 0  # valid-looking foreign flow never reached the callback
    assert "flow-estimator" not in res["rejected_by_source"]
    assert res["rejected"].get("out-of-order", 0) == sum(
        r.get("out-of-order", 0) for r in res["rejected_by_source"].values())
    # The 15 Hz timer fired at every grid point of the flood window (late perhaps, never skipped).
    dues = [due for due, _late in res["ticks"] if t0 <= due <= t1]
    expected = (t1 - t0) * 15 / 1e9
    assert abs(len(dues) - expected) <= 1.5, (len(dues), expected)
    # Every payload that arrived is accounted for, with a reason its kind allows.
    for kind in KINDS:
        src = f"intruder-{kind}"
        # Its first payloads may be counted under its provisional name, the GID's name hash, until its
        # name token reaches the subscriber (rig.runtime.wire): both are this publisher's.
        spellings = (src, wire.UNRESOLVED + wire.name_hash(src).hex())
        arrived = sum(res["by_source"].get(n, 0) for n in spellings)
        reasons = dict(sum((Counter(res["rejected_by_source"].get(n, {})) for n in spellings), Counter()))
        pending = sum(res["pending"].get(n, 0) for n in spellings)
        assert res["by_source"].get(src, 0) > 0, kind  # named
        assert arrived > 0, kind
        assert set(reasons) <= ALLOWED[kind], (kind, reasons)
        assert sum(reasons.get(r, 0) for r in OWN_REASONS[kind]) > 0, (kind, reasons)
        assert sum(reasons.values()) + pending == arrived, (kind, reasons, arrived)
    # The recording: typed rig/flow holds only what decodes (both libraries decode every typed message),
    # the rest is in rig/rejected byte for byte, with its publisher and the reason.
    decoded = decode_all(tmp_path / "rig.mcap")
    sources = {f.source for f in decoded["rig/flow"]}
    assert sources <= {"genuine", "foreign"} and "genuine" in sources
    rejected = [codec.decode(m.Rejected, d) for _t, d in read_file_order(tmp_path / "rig.mcap")["rig/rejected"]]
    by_kind: dict[str, int] = {}
    provisional = {wire.UNRESOLVED + wire.name_hash(f"intruder-{k}").hex(): f"intruder-{k}" for k in KINDS}
    for r in rejected:
        kind = provisional.get(r.publisher, r.publisher).removeprefix("intruder-")
        assert kind in ("random", "empty", "truncated", "huge-string"), r.publisher
        assert r.topic == "rig/flow" and r.reason == "decode" and r.type == "rig_msgs/msg/OpticalFlow"
        by_kind[kind] = by_kind.get(kind, 0) + 1
    assert set(by_kind) == {"random", "empty", "truncated", "huge-string"}
    assert len(rejected) == sum(rec.rejected.values())
