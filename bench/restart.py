"""Restart times after kill -9 (issue 15): median and p90 of N restarts of each service in a real-time hover.

    .venv/bin/python bench/restart.py [--repeats 5] [--hogs 0] [--no-standby] [--out runs/bench-restart]

One real-time hover with every service, 3 m up, failsafe hold and auto_resume (as bench/faults.py), so
that the flight goes on through every fault. Each round kills every service in turn with SIGKILL, each
once its standby is ready (services.NAME.standby; --no-standby: without standbys, a new process per
restart as before). Per kill: the liveliness token rig/alive/NAME back after the kill, and, from the
recording, the first message of the restarted service (its main topic; the recorder: its new file).
--hogs N runs N busy loops (normal priority) beside the rig. Prints the machine's
sum(range(3*10**7)) time and the table of docs/realtime.md; writes OUT/restart.json.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.rigrun import RigRun
from rig.record.mcap_tools import recover
from rig.runtime.ros2_graph import zenoh_key
from rig.tools.faults import PhaseWatch, TokenWatch, event_data, kill_for_restart, recorded_back_s, wait_publishing

SERVICES = ("moving-deck", "vehicle-plant", "camera-renderer", "flow-estimator", "controller", "ground-station",
            "recorder")
HOG = "while True: pass"


def machine_speed() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "sum(range(3*10**7))"], check=True)
    return time.perf_counter() - t0


def median_p90(xs: list[float | None]) -> str:
    v = sorted(x for x in xs if x is not None)
    if not v:
        return "-"
    p90 = v[min(len(v) - 1, math.ceil(0.9 * len(v)) - 1)]
    return f"{statistics.median(v):.3f} / {p90:.3f}"


def _on_event(sample: Any, restarted: list[dict[str, str]]) -> None:
    from protocol import codec
    from protocol import messages as m

    try:
        ev = codec.decode(m.Event, sample.payload.to_bytes())
    except codec.DecodeError:
        return
    if ev.code == "service.restarted":
        restarted.append(event_data(ev))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--hogs", type=int, default=0)
    ap.add_argument("--no-standby", action="store_true")
    ap.add_argument("--out", default="runs/bench-restart")
    ap.add_argument("--without", default="", help="services left out, as rig up --without (e.g. ground-station)")
    args = ap.parse_args()
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    speed = machine_speed()
    print(f"sum(range(3*10**7)): {speed:.2f} s; hogs {args.hogs}; standby {not args.no_standby}", flush=True)
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(args.hogs)]
    run = out / "rig"
    left_out = [x for x in args.without.split(",") if x]
    services = [x for x in SERVICES if x not in left_out]
    extra = [a for s in SERVICES for a in ("--set", f"services.{s}.max_restarts={10 * args.repeats}")]
    if left_out:
        extra += ["--without", ",".join(left_out)]
    if args.no_standby:
        extra += [a for s in SERVICES for a in ("--set", f"services.{s}.standby=false")]
    rig = RigRun(run, "--clock", "realtime", "--set", "scenario.land_at=-1", "--duration", "3600",
                 "--set", "run.startup_timeout=60",
                 "--set", "controller.failsafe.auto_resume=true", "--set", 'controller.failsafe.behaviour="hold"',
                 "--set", "scenario.stop_after_touchdown=-1", "--set", "vehicle.initial_position=[0.0, 0.0, -3.0]",
                 *extra)
    kills: list[dict[str, Any]] = []
    try:
        rig.wait_ready()
        tokens, phases = TokenWatch(rig.session()), PhaseWatch(rig.session())
        standbys = None if args.no_standby else TokenWatch(rig.session(), "rig/standby/*")
        # live: the supervisor's restart events (the recorder's own are published while it is down)
        restarted: list[dict[str, str]] = []
        events_sub = rig.session().declare_subscriber(zenoh_key("rig/events"), lambda smp: _on_event(smp, restarted))
        if phases.wait({"hover"}, 0.0, 60.0) is None:
            raise RuntimeError("the rig never hovered")
        for rnd in range(args.repeats):
            for name in services:
                if rig.proc.poll() is not None:
                    raise RuntimeError(f"the rig ended (exit {rig.proc.returncode}); see {rig.log_path}")
                if args.no_standby:
                    time.sleep(1.0)  # the previous restart's start-up done, as a standby would be ready
                row = {"round": rnd, **kill_for_restart(rig.pids, rig.session(), tokens, standbys, name, 120.0)}
                # Each kill from a running rig: the restarted service publishing again (a restarted plant
                # integrates the run's time from 0 first, and the camera and flow wait for its odometry).
                row["publishing"] = wait_publishing(rig.session(), name, row["wall_ns"], 60.0)
                kills.append(row)
                print(row, flush=True)
        time.sleep(1.0)  # the last restart's events on their way
        events_sub.undeclare()
        tokens.close()
        phases.close()
        if standbys is not None:
            standbys.close()
    finally:
        code = rig.close(timeout=120)
        for h in hogs:
            h.kill()
            h.wait()
    files = []
    for p in sorted(run.glob("rig*.mcap")):
        fixed = out / p.name  # the killed recorders' files, recovered (same names: rig.mcap, rig.1.mcap, ...)
        recover(p, fixed)
        files.append(fixed)
    for row in kills:
        row["recorded_back_s"] = recorded_back_s(files, row["service"], row["wall_ns"])
    promoted = {s: sum(1 for d in restarted if d.get("service") == s and d.get("standby") == "True")
                for s in SERVICES}
    report = {"command": " ".join(sys.argv), "sum_range_s": round(speed, 3), "hogs": args.hogs,
              "standby": not args.no_standby, "rig_exit_code": code, "kills": kills, "promoted": promoted}
    (out / "restart.json").write_text(json.dumps(report, indent=2))
    print(f"\nsum(range(3*10**7)) {speed:.2f} s, {args.hogs} hogs, standby {not args.no_standby}: "
          "median / p90 (s) of the kills after kill -9")
    print("\n| service | kills | standby promoted | answering | token back (seen) | in the recording |"
          "\n|---|---|---|---|---|---|")
    for name in services:
        rows = [r for r in kills if r["service"] == name]
        seen = sum(1 for r in rows if r["token_back_s"] is not None)
        print(f"| {name} | {len(rows)} | {promoted[name]} | {median_p90([r['answer_s'] for r in rows])} | "
              f"{median_p90([r['token_back_s'] for r in rows])} ({seen}) | "
              f"{median_p90([r['recorded_back_s'] for r in rows])} |")
    missing = [r for r in kills if r["answer_s"] is None or r["new_pid"] is None]
    print(f"\nnot restarted: {missing}; rig exit {code}")
    return 0 if not missing and code == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
