"""Fuzzing the running rig over Zenoh (a smaller campaign than bench/fuzz.py): every subscribed topic
of every service gets random and mutated payloads from a fake publisher; the rig must reject each
one for the predicted reason, lose no process and keep flying."""

from __future__ import annotations

from pathlib import Path

from rig.config import defaults
from rig.record.analysis import messages
from rig.runtime.validation import limits_from_config
from rig.tools.fuzz_payloads import COMMAND_KEY
from rig.tools.fuzz_rig import fuzz_rig
from tests.conftest import RigProcess

PER_TOPIC = 300
# In bursts of 32 (half an untrusted queue, validation.untrusted_queue), each judged by every subscriber
# before the next: the campaign is about content checks at any machine speed, not a flood
# (bench/flood.py is); the ground station (nice 5) beside a CPU hog dropped a third at 250/s.
# As bench/fuzz.py: a flow problem (a failed image pair, an estimator behind on a loaded machine) is a
# failsafe episode that resumes by itself and is reported, not the end of the hover; any other alarm,
# a death or a payload accepted against the prediction still fails the test.
HOVER = ["--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "120",
         "--set", "controller.failsafe.auto_resume=true"]
FLOW_ALARMS = ("flow status failed", "flow stale", "flow too old")


def test_fuzz_every_subscribed_topic_of_every_service_over_zenoh(tmp_path: Path) -> None:
    out = tmp_path / "fuzz"
    rig = RigProcess(out, *HOVER)
    try:
        rig.wait_ready()
        rig.wait_alive(["controller", "flow-estimator", "camera-renderer", "vehicle-plant", "moving-deck",
                        "ground-station", "recorder"])
        report = fuzz_rig(rig.session(), out, limits_from_config(defaults()), PER_TOPIC, seed=8, rate_hz=1000, burst=32,
                            tolerate=FLOW_ALARMS)
    finally:
        log = rig.close()
    assert report["ok"], report["problems"]
    topics = {r["topic"]: r for r in report["per_topic"]}
    # Every input of every service was fuzzed (vision mode: the whole rig).
    assert set(topics) >= {"rig/flow", "rig/control/thrust", "rig/deck/info", "rig/vehicle/contact",
                           "rig/vehicle/odom", "rig/deck/odom", "rig/vehicle/imu", "rig/camera/image",
                           "rig/camera/info", "rig/flow/tracks", "rig/controller/status", "rig/events",
                           "rig/ground/command_result", COMMAND_KEY}
    assert set(topics["rig/deck/odom"]["subscribers"]) == {"vehicle-plant", "camera-renderer", "ground-station"}
    for r in topics.values():
        assert r["sent"] == PER_TOPIC
        assert set(r["arrived"].values()) == {PER_TOPIC}
        for service in r["subscribers"]:
            got = r["observed"][service]
            if r["topic"] != COMMAND_KEY:
                assert sum(got.values()) == PER_TOPIC, (r["topic"], service, got)  # every payload refused
        assert r["predicted"].get("decode", 0) > 0
    kinds = set().union(*(r["kinds"] for r in topics.values()))
    assert kinds == {"bitflip", "truncate", "length", "nan", "extreme", "random", "duplicate", "stale", "future"}
    assert report["status_messages"] > 0 and "hover" in report["phases"]
    if report["phases"] != ["hover"]:  # the tolerated flow episodes only (fuzz_rig checked the alarms)
        assert report["phases"] == ["failsafe", "hover"] and report["failsafe_alarms"], report
        print("failsafe episodes during the campaign:", report["failsafe_alarms"])
    assert rig.proc.returncode == 0, log[-3000:]
    # The counters were published on rig/diagnostics too, and reached the recording.
    diag = [d for d in messages(out / "rig.mcap", "rig/diagnostics") if d.service == "vehicle-plant"]
    thrust = [t for d in diag for t in d.topics if t.topic == "rig/control/thrust"]
    assert thrust and max(t.rejected for t in thrust) >= PER_TOPIC
