"""Hardware in the loop: `rig up --without` rules and the missing-topic report."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import zenoh

from rig.config import ConfigError, load
from rig.runtime.ros2_graph import zenoh_key
from rig.supervise.hil import apply_without
from rig.supervise.topic_watch import TopicWatch, required_topics
from tests.conftest import endpoint, run_rig, summary


def test_lockstep_refuses_to_leave_out_a_participant(tmp_path: Path) -> None:
    proc = run_rig(tmp_path / "run", "--without", "camera-renderer,flow-estimator", timeout=60)
    assert proc.returncode == 2
    err = proc.stderr
    assert "--without camera-renderer,flow-estimator" in err and "lockstep participants" in err
    assert "--clock realtime" in err and not (tmp_path / "run" / "summary.json").exists()


def test_without_rules() -> None:
    cfg = load()
    apply_without(cfg, ["ground-station", "recorder"])  # not lockstep participants
    assert not cfg["services"]["ground-station"]["enabled"]
    oracle = load(sets=['flow.mode="oracle"'])
    apply_without(oracle, ["camera-renderer"])  # not needed with oracle flow: nothing to replace
    rt = load(sets=['run.clock="realtime"'])
    apply_without(rt, ["vehicle-plant", "flow-estimator"])
    assert not rt["services"]["vehicle-plant"]["enabled"]
    with pytest.raises(ConfigError, match="is a lockstep participant"):
        apply_without(load(), ["controller"])
    with pytest.raises(ConfigError, match="unknown service 'camera'"):
        apply_without(rt, ["camera"])


def test_required_topics_are_the_continuous_contract_streams() -> None:
    subs = {"controller": ["rig/flow", "rig/deck/info", "rig/vehicle/contact", "rig/ground/command"],
            "flow-estimator": ["rig/vehicle/imu", "rig/camera/info", "rig/camera/image"],
            "vehicle-plant": ["rig/control/thrust", "rig/deck/odom"]}
    req = required_topics(subs)
    assert req == {"rig/flow": ["controller"], "rig/deck/info": ["controller"],
                   "rig/vehicle/imu": ["flow-estimator"], "rig/camera/info": ["flow-estimator"],
                   "rig/camera/image": ["flow-estimator"], "rig/control/thrust": ["vehicle-plant"],
                   "rig/deck/odom": ["vehicle-plant"]}  # events (contact, commands) cannot be awaited


def test_topic_watch_names_the_silent_topics() -> None:
    ep = endpoint()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(conf) as watcher_session:
        pconf = zenoh.Config()
        pconf.insert_json5("mode", '"client"')
        pconf.insert_json5("connect/endpoints", json.dumps([ep]))
        pconf.insert_json5("scouting/multicast/enabled", "false")
        with zenoh.open(pconf) as pub_session:
            watch = TopicWatch({"rig/flow": ["controller"], "rig/deck/info": ["controller"]}, time.monotonic())
            watch.start(watcher_session)
            deadline = time.monotonic() + 10.0
            while "rig/flow" not in watch.seen:
                assert time.monotonic() < deadline, "rig/flow never seen"
                pub_session.put(zenoh_key("rig/flow"), b"x")  # until the subscription has propagated
                time.sleep(0.02)
            assert watch.due() and watch.missing() == ["rig/deck/info"]
            text = watch.report(7.0)
    assert text.startswith("no publisher within run.startup_timeout = 7 s for: rig/deck/info (consumed by "
                           "controller; normally published by moving-deck)")
    assert "rig/flow" not in text and watch.reported and not watch.due()


def test_a_missing_topic_fails_the_real_time_run_by_name(tmp_path: Path) -> None:
    t0 = time.monotonic()
    proc = run_rig(tmp_path / "run", "--clock", "realtime", "--duration", "120", "--without", "camera-renderer",
                   "--set", "run.startup_timeout=4", timeout=90)
    wall = time.monotonic() - t0
    assert proc.returncode == 1, proc.stdout[-2000:]
    assert wall < 40, wall  # reported after the timeout, instead of running (or hanging) for 120 s
    errors = summary(tmp_path / "run")["run"]["errors"]
    assert len(errors) == 1 and summary(tmp_path / "run")["run"]["stop_reason"] == "missing topic"
    for topic in ("rig/camera/image", "rig/camera/info"):
        assert f"{topic} (consumed by flow-estimator; normally published by camera-renderer)" in errors[0]
    # The estimator runs but waits for images: its output is named after the root cause.
    assert errors[0].index("Also silent, as their publishers wait on those inputs: rig/flow.") > errors[0].index(
        "rig/camera/info")
    assert "rig/vehicle/imu" not in errors[0] and "rig/deck" not in errors[0]
    from rig.record.analysis import messages

    events = [e for e in messages(tmp_path / "run" / "rig.mcap", "rig/events") if e.code == "topic.missing"]
    assert len(events) == 1 and events[0].level == 40 and events[0].source == "supervisor"
