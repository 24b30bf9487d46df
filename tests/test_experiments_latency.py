"""latency-sweep and merge: timing in the recordings, onset against the delay-margin prediction,
shards merged equal to the unsharded sweep. One small sweep (oracle flow with noise 0.02 1/s,
landing from 1.5 m, pure eq 25) is shared by the tests of this module."""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from protocol.stamps import to_ns
from rig.experiments import sweep
from rig.record.analysis import messages, stamp_s

LATENCIES = (0.0, 33.0, 66.0, 100.0, 150.0)
ARGS = ["--latency", ",".join(f"{x:g}" for x in LATENCIES), "--rate", "15", "--gain", "6", "--omega-star", "0.1",
        "--seed", "1", "--jobs", "2"]


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("sweep")
    dirs = {"full": base / "full", "s0": base / "s0", "s1": base / "s1", "merged": base / "merged"}
    assert sweep.main([*ARGS, "--out", str(dirs["full"])]) == 0
    assert sweep.main([*ARGS, "--out", str(dirs["s0"]), "--shard", "0/2"]) == 0
    assert sweep.main([*ARGS, "--out", str(dirs["s1"]), "--shard", "1/2"]) == 0
    assert sweep.merge_main([str(dirs["s1"]), str(dirs["s0"]), "--out", str(dirs["merged"])]) == 0
    return dirs


def rows(d: Path) -> list[dict]:
    return json.loads((d / "sweep.json").read_text())["rows"]


def test_table_has_the_columns_and_one_row_per_run(sweeps: dict[str, Path]) -> None:
    header = (sweeps["full"] / "sweep.csv").read_text().splitlines()[0].split(",")
    for col in ("latency_ms", "rate_hz", "gain", "onset_height", "predicted_onset_height", "oscillation_hz",
                "predicted_oscillation_hz", "dir"):
        assert col in header
    rs = rows(sweeps["full"])
    assert [r["latency_ms"] for r in rs] == list(LATENCIES)
    for r in rs:
        run = sweeps["full"] / r["dir"]
        assert (run / "rig.mcap").is_file() and (run / "summary.json").is_file()
        assert json.loads((run / "summary.json").read_text())["run"]["ok"]
    assert (sweeps["full"] / "sweep.png").stat().st_size > 10_000


def test_commands_at_the_rate_and_lagging_by_the_latency(sweeps: dict[str, Path]) -> None:
    for r in rows(sweeps["full"]):
        rec = sweeps["full"] / r["dir"] / "rig.mcap"
        thrust = messages(rec, "rig/control/thrust")
        t = np.array([stamp_s(c) for c in thrust])
        assert len(t) > 100
        assert np.allclose(np.diff(t), 1.0 / r["rate_hz"], atol=1e-6)  # spaced at 15 Hz in sim time
        lags = np.array([stamp_s(c) - to_ns(c.input_stamp) / 1e9 for c in thrust if to_ns(c.input_stamp) > 0])
        assert len(lags) > 0.9 * len(t)
        latency = r["latency_ms"] / 1e3
        assert lags.min() >= latency - 1e-9  # each command's input is at least L old
        # ... and no older than L plus one flow interval (30 Hz): the link delays, it does not starve.
        assert lags.max() <= latency + 1.0 / 30.0 + 1e-9
        if latency > 0:
            links = messages(rec, "rig/links")
            assert any(ls.topic == "rig/flow" and ls.subscriber == "controller" and ls.latency_ms == r["latency_ms"]
                       for msg in links for ls in msg.links)


def test_onset_rises_with_latency_and_matches_the_delay_margin(sweeps: dict[str, Path]) -> None:
    rs = rows(sweeps["full"])
    assert all(r["onset_detected"] for r in rs)
    onset = [r["onset_height"] for r in rs]
    assert all(b > a for a, b in itertools.pairwise(onset)), onset
    for r in rs:
        if r["latency_ms"] >= 66.0:
            assert 0.5 < r["onset_height"] / r["predicted_onset_height"] < 2.0, r
            assert 0.8 < r["oscillation_hz"] / r["predicted_oscillation_hz"] < 1.25, r
        # The flow sample the controller used was as old as injected (on the 30 Hz flow grid).
        assert r["latency_ms"] - 1e-6 <= r["flow_age_ms"] < r["latency_ms"] + 1e3 / 30.0


def test_two_shards_merged_equal_the_unsharded_sweep(sweeps: dict[str, Path]) -> None:
    s0, s1 = rows(sweeps["s0"]), rows(sweeps["s1"])
    assert [r["index"] for r in s0] == [0, 2, 4] and [r["index"] for r in s1] == [1, 3]
    full_csv = (sweeps["full"] / "sweep.csv").read_text()
    merged_csv = (sweeps["merged"] / "sweep.csv").read_text()
    assert len(full_csv.splitlines()) == len(LATENCIES) + 1
    assert merged_csv.splitlines() == full_csv.splitlines()
    assert rows(sweeps["merged"]) == rows(sweeps["full"])
    meta = json.loads((sweeps["merged"] / "sweep.json").read_text())["meta"]
    assert meta["missing_indices"] == []
    for r in rows(sweeps["merged"]):  # the merged runs/NAME point into the shards
        link = sweeps["merged"] / r["dir"]
        assert link.is_symlink() and (link / "rig.mcap").is_file()
        shard = sweeps["s0"] if r["index"] % 2 == 0 else sweeps["s1"]
        assert link.resolve() == (shard / r["dir"]).resolve()


def test_merge_refuses_shards_of_different_sweeps(sweeps: dict[str, Path], tmp_path: Path) -> None:
    other = tmp_path / "other"
    other.mkdir()
    data = json.loads((sweeps["s0"] / "sweep.json").read_text())
    data["meta"]["specs"] = data["meta"]["specs"][:-1]
    (other / "sweep.json").write_text(json.dumps(data))
    with pytest.raises(SystemExit, match="not a shard of the same sweep"):
        sweep.merge(tmp_path / "m", [sweeps["s1"], other])


def test_shards_partition_the_runs() -> None:
    ap = sweep.build_parser()
    args = ap.parse_args(["--out", "x", "--latency", "0,50,100", "--gain", "4,8", "--runs", "2"])
    specs = sweep.build_specs(args)
    assert len(specs) == 12 and len({s.name for s in specs}) == 12
    assert [s.index for s in specs] == list(range(12))
    assert [(s.latency_ms, s.gain, s.seed) for s in specs[:3]] == [(0.0, 4.0, 1), (0.0, 4.0, 2), (0.0, 8.0, 1)]
    parts = [sweep.select_shard(specs, (i, 5)) for i in range(5)]
    assert [s.index for s in parts[3]] == [3, 8]
    assert sorted(s.index for part in parts for s in part) == list(range(12))
    assert sweep.parse_shard("3/5") == (3, 5)
    for bad in ("5/5", "1", "-1/2"):
        with pytest.raises(argparse.ArgumentTypeError):
            sweep.parse_shard(bad)


def test_fig3_with_latency_oscillates_and_the_detector_starts_the_final_approach(tmp_path: Path) -> None:
    """fig3 at 100 ms / 15 Hz with controller.oscillation.trigger_final (no comparison run, to keep
    it short): the y bias settles near -1 m, the landing oscillates near the predicted height, the
    de Croon detector fires and the final approach puts the vehicle down."""
    from rig.experiments import fig3

    out = tmp_path / "fig3"
    assert fig3.main(["--out", str(out), "--in-process", "--no-compare", "--final-on-oscillation"]) == 0
    r = json.loads((out / "summary.json").read_text())["fig3"]["latency"]
    assert r["latency_ms"] == 100.0 and r["rate_hz"] == 15.0 and r["flow_age_ms"] == pytest.approx(100.0)
    assert r["relative_y_before_landing"] == pytest.approx(-1.0, abs=0.1)
    assert r["estimate_y_before_landing"] == pytest.approx(-1.0, abs=0.15)
    on = r["onset"]
    assert on["detected"] and on["time_s"] > fig3.LAND_AT
    assert 0.5 < on["height_m"] / r["predicted_onset_height"] < 2.0
    assert on["frequency_hz"] == pytest.approx(r["predicted_oscillation_hz"], rel=0.25)
    online = r["online_detection"]
    assert online is not None and on["time_s"] < online["time_s"] < r["touchdown_s"]
    events = [e for e in messages(out / "latency" / "rig.mcap", "rig/events") if e.code == "landing.final_approach"]
    assert len(events) == 1
    # The first controller step after the detection at which the flow says the vehicle descends
    # (w_z > 0): never at the bottom of a kick, from which the open-loop descent would fall.
    t_final, first = stamp_s(events[0]), online["time_s"] + 1.0 / 15.0
    steps = [(stamp_s(st), st.w_measured.z) for st in messages(out / "latency" / "rig.mcap", "rig/controller/status")
             if first - 1e-6 <= stamp_s(st) <= t_final + 1e-6]
    assert steps and steps[-1][0] == pytest.approx(t_final) and steps[-1][1] > 0.0
    assert all(wz <= 0.0 for _t, wz in steps[:-1])
    assert t_final - first < 1.0 / r["predicted_oscillation_hz"]  # within one oscillation
    assert r["rebounds"] == 0  # the open-loop final approach does not climb back
    assert (out / "fig3.png").stat().st_size > 10_000 and (out / "fig3_landing.png").stat().st_size > 10_000
