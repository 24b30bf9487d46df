"""Fault figures (issue 8): time to detect and restart each service, time to failsafe, recorder loss.

    .venv/bin/python bench/faults.py [--rounds 3] [--out runs/bench-faults]

One real-time hover with every service, 3 m up, with controller.failsafe.behaviour = hold and
auto_resume = true, so that each fault starts from a hover (with the default descend failsafe a
2 m hover reaches the deck in about 2.9 s, before a frozen camera is caught and restarted: see
docs/reliability.md): each round kills every service in turn with SIGKILL, then freezes each with
SIGSTOP (caught by the liveliness watch: zenoh.lease_ms, then run.liveliness_grace), then kills the
recorder. Per fault: liveliness token gone / back (restart) after the fault, the controller's
phases, time back in hover. From the recording: time from the last flow sample to the failsafe
status, the plant's command timeouts. The recorder's files are recovered (`rig mcap recover`) and
the data lost at each kill measured. Writes OUT/faults.json and prints the tables of
docs/reliability.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.rigrun import RigRun
from protocol.stamps import to_ns
from rig.record.analysis import messages, records
from rig.record.mcap_tools import recover
from rig.tools.faults import PhaseWatch, TokenWatch, event_data, inject, recorded_events

SERVICES = ("moving-deck", "vehicle-plant", "camera-renderer", "flow-estimator", "controller", "ground-station")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="runs/bench-faults")
    args = ap.parse_args()
    out = Path(args.out)
    run = out / "rig"
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    rig = RigRun(run, "--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "3600",
                 "--set", "controller.failsafe.auto_resume=true",
                 "--set", 'controller.failsafe.behaviour="hold"', "--set", "scenario.stop_after_touchdown=-1",
                 "--set", "vehicle.initial_position=[0.0, 0.0, -3.0]",
                 *[a for s in (*SERVICES, "recorder") for a in ("--set", f"services.{s}.max_restarts=100")])
    faults: list[dict[str, Any]] = []
    recorder_kills: list[dict[str, Any]] = []
    try:
        rig.wait_ready()
        tokens, phases = TokenWatch(rig.session()), PhaseWatch(rig.session())
        if phases.wait({"hover"}, 0.0, 60.0) is None:
            raise RuntimeError("the rig never hovered")
        for rnd in range(args.rounds):
            for sig in (signal.SIGKILL, signal.SIGSTOP):
                for name in SERVICES:
                    if rig.proc.poll() is not None:
                        raise RuntimeError(f"the rig ended (exit {rig.proc.returncode}); see {rig.log_path}")
                    f = inject(rig.pids, tokens, phases, name, sig, recover={"hover"}, recover_timeout=30.0)
                    row = {"round": rnd, **f.as_dict()}
                    faults.append(row)
                    print(row, flush=True)
            for _ in range(2):
                time.sleep(3.0)  # let it record: the loss is measured against what a kill leaves
                current = sorted(run.glob("rig*.mcap"), key=lambda p: p.stat().st_mtime)[-1]
                t_kill_ns = time.time_ns()
                f = inject(rig.pids, tokens, None, "recorder", signal.SIGKILL)
                snap = out / f"killed-{len(recorder_kills)}.mcap"
                shutil.copy(current, snap)
                fixed = out / f"recovered-{len(recorder_kills)}.mcap"
                n = recover(snap, fixed)
                last = max(r.log_ns for r in records(fixed))
                recorder_kills.append({"file": current.name, "recovered_messages": n,
                                       "lost_s": round((t_kill_ns - last) / 1e9, 3),
                                       "restart_s": f.token_back_s, "token_gone_s": f.token_gone_s})
                print(recorder_kills[-1], flush=True)
        tokens.close()
        phases.close()
    finally:
        code = rig.close(timeout=120)
    # From the recordings (every file the recorders wrote, recovered where needed).
    files = []
    for p in sorted(run.glob("rig*.mcap")):
        fixed = out / f"full-{p.name}"
        recover(p, fixed)
        files.append(fixed)
    events = recorded_events(files)
    flow = sorted(to_ns(x.header.stamp) for p in files for x in messages(p, "rig/flow"))
    failsafes = [(to_ns(e.header.stamp), event_data(e).get("reason", e.text)) for e in events
                 if e.code == "phase.failsafe"]
    for row in faults:
        if "failsafe" not in row["phases"]:
            continue
        w = row["wall_ns"]
        window = [(t, why) for t, why in failsafes if w <= t <= w + ((row["token_back_s"] or 0.0) + 3.0) * 1e9]
        before = [t for t in flow if t <= w]
        if window and before:
            row["last_flow_to_failsafe_s"] = round((window[0][0] - before[-1]) / 1e9, 3)
            row["failsafe_alarm"] = window[0][1]
    timeouts = [e for e in events if e.code == "plant.command_timeout"]
    report = {"command": " ".join(sys.argv), "rig_exit_code": code, "faults": faults, "recorder": recorder_kills,
              "plant_command_timeouts": len(timeouts),
              "events": {c: sum(1 for e in events if e.code == c) for c in sorted({e.code for e in events})}}
    (out / "faults.json").write_text(json.dumps(report, indent=2))

    def med(xs: list[float]) -> str:
        xs = [x for x in xs if x is not None]
        return f"{statistics.median(xs):.2f} (max {max(xs):.2f})" if xs else "-"

    print("\n| service | signal | n | token gone (s) | restarted (s) | failsafe | back in hover (s) | "
          "last flow -> failsafe (s) |\n|---|---|---|---|---|---|---|---|")
    # (a failsafe is "flow stale" when the flow stopped; a restarted plant or deck can make one image
    # pair fail to track, "flow status failed": the alarm of each is in faults.json)
    for sig in ("SIGKILL", "SIGSTOP"):
        for name in SERVICES:
            rows = [r for r in faults if r["service"] == name and r["signal"] == sig]
            fs = sum(1 for r in rows if "failsafe" in r["phases"])
            ok = sum(1 for r in rows if r["new_pid"] and r["recovered_s"] is not None)
            print(f"| {name} | {sig} | {len(rows)} (recovered {ok}) | {med([r['token_gone_s'] for r in rows])} | "
                  f"{med([r['token_back_s'] for r in rows])} | {fs}/{len(rows)} | "
                  f"{med([r['recovered_s'] for r in rows])} | "
                  f"{med([r.get('last_flow_to_failsafe_s') for r in rows])} |")
    print("\n| recorder kill | recovered messages | lost (s) | recorder back (s) |\n|---|---|---|---|")
    for i, r in enumerate(recorder_kills):
        print(f"| {i} ({r['file']}) | {r['recovered_messages']} | {r['lost_s']} | {r['restart_s']} |")
    print(f"\nplant command timeouts {len(timeouts)}; events {report['events']}; rig exit {code}")
    failed = [r for r in faults if not (r["new_pid"] and r["recovered_s"] is not None)]
    lost = [r for r in recorder_kills if r["lost_s"] > 1.0]
    print(f"not recovered: {failed}; recorder losses > 1 s: {lost}")
    return 0 if not failed and not lost and code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
