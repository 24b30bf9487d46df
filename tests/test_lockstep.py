"""Lockstep over real Zenoh sessions and real processes: determinism and exact latency."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from protocol.stamps import to_ns
from rig.record.analysis import messages, stamp_s
from tests.conftest import file_order, run_rig, summary, topic_digests

# Sensor noise on, so that a wrong ordering or a missed input changes the bytes.
NOISY = ["--set", "flow.mode=oracle", "--set", "flow.noise=0.02", "--set", "vehicle.imu.gyro_noise=0.01",
         "--set", "vehicle.gust_std=0.05", "--duration", "4", "--set", "scenario.land_at=2"]


def test_same_config_and_seed_give_the_same_stream(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for out, seed in ((a, "7"), (b, "7"), (c, "8")):
        proc = run_rig(out, *NOISY, "--seed", seed)
        assert proc.returncode == 0, proc.stderr[-3000:]
    da, db, dc = topic_digests(a / "rig.mcap"), topic_digests(b / "rig.mcap"), topic_digests(c / "rig.mcap")
    for topic in ("rig/vehicle/odom", "rig/vehicle/imu", "rig/flow", "rig/control/thrust", "rig/controller/status"):
        assert topic in da
    assert da == db
    # The file itself is the same: per topic, the same messages in the same order (equal log times,
    # such as every service's rig/diagnostics at each whole second, included).
    fa, fb = file_order(a / "rig.mcap"), file_order(b / "rig.mcap")
    assert set(fa) == set(da) and len(fa["rig/diagnostics"]) >= 3 * 4
    for topic in fa:
        assert fa[topic] == fb[topic], topic
    # Another seed changes the noisy topics (the digests are not trivially equal).
    assert da["rig/flow"] != dc["rig/flow"] and da["rig/vehicle/imu"] != dc["rig/vehicle/imu"]


def test_in_process_mode_gives_the_same_stream_as_processes(tmp_path: Path) -> None:
    a, b = tmp_path / "dist", tmp_path / "inproc"
    assert run_rig(a, *NOISY).returncode == 0
    proc = run_rig(b, *NOISY, "--in-process")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert topic_digests(a / "rig.mcap") == topic_digests(b / "rig.mcap")


def test_latency_is_exact_in_sim_time(tmp_path: Path) -> None:
    out = tmp_path / "lat"
    latency = 0.050
    proc = run_rig(out, "--duration", "3", "--latency", "rig/flow@controller=50", "--set", "scenario.land_at=-1",
                   "--set", "flow.mode=oracle")
    assert proc.returncode == 0, proc.stderr[-3000:]
    rec = out / "rig.mcap"
    flow_stamps = np.array(sorted(stamp_s(f) for f in messages(rec, "rig/flow")))
    status = messages(rec, "rig/controller/status")
    checked = 0
    for st in status:
        t = stamp_s(st)
        visible = flow_stamps[flow_stamps <= t - latency + 1e-9]
        if len(visible) == 0:
            assert st.input_stamp.sec == 0 and st.input_stamp.nanosec == 0
            continue
        # The newest flow sample stamped at or before t - L, and nothing newer, was used.
        assert abs(stamp_s(st) - t) < 1e-12
        assert abs((st.input_stamp.sec + st.input_stamp.nanosec * 1e-9) - visible[-1]) < 1e-9
        checked += 1
    assert checked > 30
    # What was injected is in the recording.
    links = messages(rec, "rig/links")
    assert any(ls.topic == "rig/flow" and ls.subscriber == "controller" and ls.latency_ms == 50.0
               for msg in links for ls in msg.links)
    assert summary(out)["run"]["ok"]


def test_rate_limit_decimates_exactly(tmp_path: Path) -> None:
    out = tmp_path / "rate"
    proc = run_rig(out, "--duration", "2", "--rate", "rig/flow@controller=10", "--set", "scenario.land_at=-1",
                   "--set", "flow.mode=oracle",
                   "--in-process")
    assert proc.returncode == 0, proc.stderr[-3000:]
    used = sorted({to_ns(s.input_stamp) for s in messages(out / "rig.mcap", "rig/controller/status")} - {0})
    gaps = np.diff(used) / 1e9
    # 30 Hz flow decimated to 10 Hz: the controller only ever sees every third sample.
    assert len(gaps) > 10 and np.allclose(gaps, 0.1, atol=1e-6)


def test_vision_rig_is_deterministic_across_processes_and_in_process(tmp_path: Path) -> None:
    args = ["--duration", "2", "--set", "scenario.land_at=1", "--set", "flow.mode=vision"]
    a, b = tmp_path / "dist", tmp_path / "inproc"
    assert run_rig(a, *args).returncode == 0
    assert run_rig(b, *args, "--in-process").returncode == 0
    da, db = topic_digests(a / "rig.mcap"), topic_digests(b / "rig.mcap")
    assert "rig/camera/image" in da and "rig/flow" in da
    assert da == db


def test_the_window_changes_the_number_of_steps_not_the_stream(tmp_path: Path) -> None:
    import hashlib
    from collections import defaultdict

    from rig.record.analysis import records

    def digests(mcap: Path, end_ns: int) -> dict[str, str]:
        # A source runs up to one window ahead: what it published past the end of the run differs.
        per: dict[str, list[tuple[int, int, bytes]]] = defaultdict(list)
        for r in records(mcap):
            # rig/links counts the messages routed so far, which includes what a source ran ahead.
            if r.log_ns <= end_ns and r.topic != "rig/links":
                per[r.topic].append((r.log_ns, r.seq, r.data))
        return {t: hashlib.sha256(b"".join(d for *_k, d in sorted(v))).hexdigest() for t, v in per.items()}

    runs = {}
    for window in ("0.02", "1.0"):
        out = tmp_path / window
        proc = run_rig(out, *NOISY, "--in-process", "--set", f"lockstep.window={window}")
        assert proc.returncode == 0, proc.stderr[-3000:]
        run = summary(out)["run"]
        runs[window] = (run["steps"], run["sim_end_s"], out / "rig.mcap")
    (steps_small, end_small, small), (steps_large, end_large, large) = runs["0.02"], runs["1.0"]
    assert end_small == end_large
    end_ns = round(end_small * 1e9)
    d_small, d_large = digests(small, end_ns), digests(large, end_ns)
    assert "rig/deck/odom" in d_small and "rig/control/thrust" in d_small
    assert d_small == d_large
    assert steps_large < steps_small  # the deck (no inputs) is stepped every few periods, not every one


def test_step_trace_accounts_for_the_wall_time_and_changes_no_byte(tmp_path: Path) -> None:
    traced, plain, inproc = tmp_path / "traced", tmp_path / "plain", tmp_path / "inproc"
    for out, extra in ((traced, ["--trace-steps"]), (plain, []), (inproc, ["--trace-steps", "--in-process"])):
        proc = run_rig(out, *NOISY, *extra)
        assert proc.returncode == 0, proc.stderr[-3000:]
    assert topic_digests(traced / "rig.mcap") == topic_digests(plain / "rig.mcap")
    assert not (plain / "lockstep_profile.json").exists()
    prof = json.loads((traced / "lockstep_profile.json").read_text())
    run = summary(traced)["run"]
    assert set(prof["services"]) == {"moving-deck", "vehicle-plant", "flow-estimator", "controller"}
    ctl = prof["services"]["controller"]
    assert ctl["steps"] >= 55  # 15 Hz for 4 s, one step each
    for phase in ("master put", "transit", "hand-off to service", "service work", "ack put", "ack transit",
                  "hand-off to master", "master work"):
        # Every phase timed; none negative (a message that arrives before its put returns ends the put
        # there: the median transit was -10.7 us in a CI run before).
        assert ctl[phase]["median_us"] >= 0 and ctl[phase]["sum_ms"] > 0, phase
    # The phases follow one another: together they are the lockstep loop's wall time, less the
    # registration and the stop steps.
    total_s = sum(prof["total_ms"].values()) / 1e3
    assert 0.7 * run["wall_s"] <= total_s <= run["wall_s"] * 1.01
    # In-process, the steps are calls: work only.
    ip = json.loads((inproc / "lockstep_profile.json").read_text())
    assert set(ip["total_ms"]) == {"service work", "master work"}
    assert ip["services"]["vehicle-plant"]["service work"]["sum_ms"] > 0


def test_a_message_that_arrives_before_its_put_returns_ends_the_put_there() -> None:
    from rig.runtime.lockstep_profile import _phases

    # master: name, step, put0, put1, ack_in, resume; service: step, received, began, ended, acked
    in_order = _phases(["c", 1, 100, 130, 400, 420], [1, 150, 160, 300, 330])
    keys = ("master put", "transit", "ack put", "ack transit")
    assert [in_order[k] for k in keys] == [30, 20, 30, 70]
    early = _phases(["c", 1, 100, 130, 320, 340], [1, 120, 160, 300, 330])  # both arrivals before the puts return
    assert [early[k] for k in keys] == [20, 0, 20, 0]
    for ph, row in ((in_order, 420), (early, 340)):
        assert min(ph.values()) >= 0 and sum(ph.values()) == row - 100  # in sequence: put0 -> resume
