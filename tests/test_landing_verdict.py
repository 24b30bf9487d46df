"""Hard landings and failsafe episodes in summary.json and on the console of `rig up` (lockstep, in-process)."""

from __future__ import annotations

import copy
import json

import pytest

from protocol import messages as m
from protocol.topics import VEHICLE_CONTACT, VEHICLE_ODOM
from rig.record.analysis import height_series, messages, messages_of, stamp_s
from rig.record.summary import SUMMARY_TOPICS, problems, summarize
from tests.conftest import run_rig, summary

FAST = ["--in-process", "--set", "flow.mode=oracle", "--set", "scenario.land_at=1.0", "--duration", "15"]


def closing_speed_before_contact(out, t_contact: float) -> float:
    """-dh/dt from the vehicle and deck odometry just before contact (independent of the contact message)."""
    h = height_series(messages(out / "rig.mcap", "rig/vehicle/odom"), messages(out / "rig.mcap", "rig/deck/odom"))
    before = h.t < t_contact
    t, hv = h.t[before][-3:], h.values[before, 0][-3:]
    return float(-(hv[-1] - hv[0]) / (t[-1] - t[0]))


def test_a_vehicle_that_falls_is_a_hard_landing(tmp_path):
    # 6 N of thrust cannot hold 0.85 kg (8.3 N): it falls 1.95 m onto the deck, whatever the controller does.
    p = run_rig(tmp_path, *FAST, "--set", "vehicle.thrust_max=6.0")
    s = summary(tmp_path)
    td = s["touchdown"]
    assert closing_speed_before_contact(tmp_path, td["time_s"]) > 2.0  # it really fell
    assert abs(td["vertical_speed"]) > 2.0 and td["hard"] and s["hard_landing"] is True
    assert s["run"]["ok"] is False and s["run"]["errors"] == []  # the rig worked; the landing did not
    assert len(s["run"]["problems"]) == 1 and "hard landing" in s["run"]["problems"][0]
    assert p.returncode == 3, p.stdout + p.stderr
    assert "HARD LANDING" in p.stdout


def test_a_hard_landing_is_flagged_from_the_odometry_when_the_contact_is_not_recorded(tmp_path):
    # The recorder leaves the contact topic out (as a starved recorder may lose it): the odometry still shows it.
    p = run_rig(tmp_path, *FAST, "--set", "vehicle.thrust_max=6.0",
                "--set", 'recorder.exclude=["rig/lockstep/**", "rig/vehicle/contact"]')
    s = summary(tmp_path)
    assert not messages(tmp_path / "rig.mcap", "rig/vehicle/contact")
    td = s["touchdown"]
    assert td["source"].startswith("odometry") and td["sample_before_s"] < 0.02  # odometry at 120 Hz
    assert closing_speed_before_contact(tmp_path, td["time_s"]) == pytest.approx(td["vertical_speed"], rel=0.05)
    assert td["vertical_speed"] > 2.0 and s["hard_landing"] is True and s["run"]["ok"] is False
    assert p.returncode == 3 and "HARD LANDING" in p.stdout


def test_a_soft_landing_is_not_flagged_and_the_safe_speed_is_the_config_key(tmp_path):
    p = run_rig(tmp_path, *FAST)
    assert p.returncode == 0, p.stdout + p.stderr
    s = summary(tmp_path)
    td = s["touchdown"]
    speed = closing_speed_before_contact(tmp_path, td["time_s"])
    assert 0.02 < speed < 0.3 and abs(abs(td["vertical_speed"]) - speed) < 0.02
    assert td["hard"] is False and s["hard_landing"] is False and td["safe_speed"] == 0.5
    assert s["run"]["ok"] is True and s["run"]["problems"] == [] and s["failsafe"] == []
    assert "HARD" not in p.stdout and "FAILSAFE" not in p.stdout
    # The same recording judged against a safe speed below this touchdown's speed is a hard landing.
    cfg = json.loads((tmp_path / "config.resolved.json").read_text())
    strict = copy.deepcopy(cfg)
    strict["scenario"]["safe_touchdown_speed"] = speed / 2
    assert summarize(tmp_path / "rig.mcap", strict)["hard_landing"] is True
    assert summarize(tmp_path / "rig.mcap", cfg)["hard_landing"] is False


def test_a_failsafe_episode_is_reported(tmp_path):
    # The controller gets one flow sample every 2 s: stale after 5 periods (0.33 s at 15 Hz), failsafe in hover.
    p = run_rig(tmp_path, *FAST, "--set", 'links=[{topic="rig/flow", subscriber="controller", rate_hz=0.5}]')
    s = summary(tmp_path)
    status = messages(tmp_path / "rig.mcap", "rig/controller/status")
    first = next(x for x in status if x.phase == "failsafe")
    (ep,) = s["failsafe"]
    assert abs(ep["start_s"] - stamp_s(first)) < 1e-6 and 0.3 < ep["start_s"] < 0.6
    assert ep["reason"].startswith("flow stale") and ep["phase"] == "failsafe"
    assert ep["ended_in"] is not None and ep["end_s"] > ep["start_s"]
    assert "FAILSAFE at" in p.stdout and "flow stale" in p.stdout


def test_out_of_range_messages_of_a_stray_publisher_make_no_touchdown(tmp_path):
    # A hover (no touchdown), then what a fuzzer put on the wire and the recorder kept: a vehicle 100 km
    # below the deck and a contact at 210 m/s, stamped within the run. No subscriber takes them (the
    # runtime's content checks), so the summary does not either.
    p = run_rig(tmp_path, "--in-process", "--set", "flow.mode=oracle", "--set", "scenario.land_at=100.0",
                "--duration", "3")
    assert p.returncode == 0, p.stdout + p.stderr
    cfg = json.loads((tmp_path / "config.resolved.json").read_text())
    got = messages_of(tmp_path / "rig.mcap", SUMMARY_TOPICS)
    genuine = summarize(tmp_path / "rig.mcap", cfg, copy.deepcopy(got))
    assert genuine["touchdown"] is None and genuine["hard_landing"] is None
    stray = copy.deepcopy(got[VEHICLE_ODOM][len(got[VEHICLE_ODOM]) // 2])
    stray.pose.pose.position.z = 1e5
    got[VEHICLE_ODOM].insert(len(got[VEHICLE_ODOM]) // 2 + 1, stray)
    assert summarize(tmp_path / "rig.mcap", cfg, copy.deepcopy(got))["touchdown"] is None
    got[VEHICLE_CONTACT].append(m.Contact(header=copy.deepcopy(stray.header), in_contact=True, height=0.05,
                                          relative_velocity=m.Vector3(z=210.95)))
    fuzzed = summarize(tmp_path / "rig.mcap", cfg, got)
    assert fuzzed["touchdown"] is None and fuzzed["hard_landing"] is None
    assert fuzzed["counts"] == genuine["counts"]
    # The same contact in range is one the controller would take: then it is the touchdown.
    got[VEHICLE_CONTACT][-1].relative_velocity.z = 2.0
    assert summarize(tmp_path / "rig.mcap", cfg, got)["hard_landing"] is True


def test_a_vehicle_that_leaves_the_deck_after_its_touchdown_is_a_failed_landing(tmp_path):
    # A soft landing, then the same recording with the vehicle climbing away after the touchdown (what a
    # failsafe whose velocity estimate missed the impact did): reported, and run.ok false.
    p = run_rig(tmp_path, *FAST, "--set", "scenario.stop_after_touchdown=2.0")
    assert p.returncode == 0, p.stdout + p.stderr
    cfg = json.loads((tmp_path / "config.resolved.json").read_text())
    got = messages_of(tmp_path / "rig.mcap", SUMMARY_TOPICS)
    landed = summarize(tmp_path / "rig.mcap", cfg, copy.deepcopy(got))
    td = landed["touchdown"]
    assert td["left_deck"] is False and abs(td["end_gear_height_m"]) < 1e-6, td
    assert problems(landed) == []
    t_touch = td["time_s"] + cfg["run"]["epoch_ns"] / 1e9
    for odom in got[VEHICLE_ODOM]:
        if stamp_s(odom) > t_touch + 0.5:
            odom.pose.pose.position.z -= 0.3 * (stamp_s(odom) - t_touch - 0.5)  # up at 0.3 m/s
    away = summarize(tmp_path / "rig.mcap", cfg, got)
    assert away["touchdown"]["left_deck"] is True and away["touchdown"]["end_gear_height_m"] > 0.3
    (problem,) = problems(away)
    assert problem.startswith("left the deck after the touchdown"), problem
    assert summary(tmp_path)["touchdown"]["left_deck"] is False  # the rig's own summary.json has the keys
