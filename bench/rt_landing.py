"""Real-time landing campaign: N default vision landings (`rig up --clock realtime`) beside 0, 1 or 2
busy-loop CPU hogs, optionally with operator tools started during a hover (issue 15).

    .venv/bin/python bench/rt_landing.py [--runs 5] [--hogs 0,1,2] [--tools] [--out runs/rt-landing]
                                         [--set KEY=VALUE ...]

Each run is `rig up --clock realtime --out OUT/hogs<N>[-tools]/run<i>` on its own loopback endpoint.
A hog is `python3 -c 'while True: pass'` at normal priority, started before the rig and killed when
the run ends (also on an error or Ctrl-C). With --tools the landing starts at --land-at (14 s) and,
at --tools-at (8 s, in hover), the bench starts at once `rig top --once`, `rig echo rig/flow --count 1`
and `rig cmd set k=<K>` (K: the configured controller.landing.k, so the law is unchanged and only
the tools' start-up load and traffic are tested).

Per run, from summary.json and rig.mcap: touchdown relative vertical speed, failsafe episodes and
their reasons, the final approach (estimated and true height, the loop delay τ and margin height the
controller measured), flow messages that failed, repeated stamps, the largest |w_z| while airborne,
the flow age at use (p50/p90/max). Then a table per condition. OUT/results.json holds all of it.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.hogs import cpu_hogs
from bench.rigrun import ROOT, RigRun

SAFE_SPEED = 0.3  # (m/s) the issue's bound on a real-time touchdown


def epoch_s(out: Path, timeout: float = 30.0) -> float:
    """The run's epoch (s, Unix time) from config.resolved.json, once the supervisor wrote it."""
    deadline = time.monotonic() + timeout
    path = out / "config.resolved.json"
    while time.monotonic() < deadline:
        try:
            return json.loads(path.read_text())["run"]["epoch_ns"] / 1e9
        except (OSError, ValueError, KeyError):
            time.sleep(0.05)
    raise RuntimeError(f"no epoch in {path}")


def run_tools(rig: RigRun, k: float, log: Path) -> list[dict[str, Any]]:
    """Start the operator tools together against the rig's endpoint; wait for each (15 s at most)."""
    endpoint = [f'--set=zenoh.endpoint="{rig.endpoint}"']
    cmds = {"top": ["top", "--once", *endpoint], "echo": ["echo", "rig/flow", "--count", "1", *endpoint],
            "cmd": ["cmd", "set", f"k={k:g}", *endpoint]}
    procs = {}
    with open(log, "w") as f:
        for name, args in cmds.items():
            procs[name] = (time.monotonic(), subprocess.Popen([sys.executable, "-m", "rig.cli", *args], cwd=ROOT,
                                                              stdout=f, stderr=subprocess.STDOUT))
        out = []
        for name, (t0, p) in procs.items():
            try:
                rc = p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                rc = None
            out.append({"tool": name, "rc": rc, "seconds": round(time.monotonic() - t0, 2)})
    return out


def one_run(out: Path, hogs: int, tools: bool, sets: list[str], args: argparse.Namespace) -> dict[str, Any]:
    # A loaded machine starts services slowly; the user's --set come after and win.
    extra = ["--set", f"run.startup_timeout={args.startup_timeout}", *[x for s in sets for x in ("--set", s)]]
    if tools:
        extra += ["--set", f"scenario.land_at={args.land_at}"]
    tool_results: list[dict[str, Any]] = []
    with cpu_hogs(hogs):
        rig = RigRun(out, "--clock", "realtime", "--duration", str(args.duration), *extra)
        try:
            rig.wait_ready()
            if tools:
                t_tools = epoch_s(out) + args.tools_at
                time.sleep(max(t_tools - time.time(), 0.0))
                k = json.loads((out / "config.resolved.json").read_text())["controller"]["landing"]["k"]
                tool_results = run_tools(rig, k, out.parent / f"{out.name}.tools.log")
            rig.proc.wait(timeout=args.duration + 60)
        finally:
            rig.close()
    res = analyse(out)
    res.update({"hogs": hogs, "tools": tool_results})
    return res


def analyse(out: Path) -> dict[str, Any]:
    """The figures of one finished run (see module doc)."""
    from protocol.stamps import to_ns
    from rig.record.analysis import height_series, messages, stamp_s

    summary = json.loads((out / "summary.json").read_text())
    cfg = json.loads((out / "config.resolved.json").read_text())
    epoch = cfg["run"]["epoch_ns"] / 1e9
    mc = out / "rig.mcap"
    td = summary.get("touchdown") or {}
    phases = summary.get("phases", [])
    res: dict[str, Any] = {
        "out": str(out), "ok": summary["run"]["ok"], "stop_reason": summary["run"].get("stop_reason"),
        "touchdown_speed": td.get("vertical_speed"), "touchdown_s": td.get("time_s"),
        "failsafes": [{"t": round(p["t"], 3), "reason": p["alarm"]} for p in phases if p["phase"] == "failsafe"],
        "final_phase": summary.get("final_phase"),
    }
    vehicle, deck = messages(mc, "rig/vehicle/odom"), messages(mc, "rig/deck/odom")
    hs = height_series(vehicle, deck)

    def h_at(t: float) -> float:
        return float(np.interp(t, hs.t, hs.values[:, 0])) if len(hs.t) else math.nan

    res["touchdown_speed_odom"] = odom_touchdown_speed(vehicle, deck, cfg["vehicle"]["gear_height"])
    res["touchdown_speed_plant"] = plant_log_touchdown_speed(out / "logs" / "vehicle-plant.log")
    if res["touchdown_speed"] is None:
        # The contact message did not reach the recording (a starved recorder): the plant's own
        # touchdown event in its log, else the recorded odometry.
        for source in ("plant", "odom"):
            if res[f"touchdown_speed_{source}"] is not None:
                res["touchdown_speed"], res["touchdown_from"] = res[f"touchdown_speed_{source}"], source
                break
    # The controller's own log, in case its status messages did not all reach the recording.
    try:
        ctl_log = (out / "logs" / "controller.log").read_text(errors="replace")
    except OSError:
        ctl_log = ""
    res["failsafes_logged"] = [ln.split("failsafe: ", 1)[-1].split(" from=")[0]
                               for ln in ctl_log.splitlines() if " phase.failsafe " in ln]
    final = next((e for e in messages(mc, "rig/events") if e.code == "landing.final_approach"), None)
    if final is not None:
        t = stamp_s(final)
        data = {kv.key: kv.value for kv in final.data}
        res["final_approach"] = {"t": round(t - epoch, 3), "h_true": round(h_at(t), 3),
                                 **{k: float(v) for k, v in data.items()}}
    t_land = next((p["t"] for p in phases if p["phase"] == "landing"), None)
    t_end = td.get("time_s") or math.inf
    flows = messages(mc, "rig/flow")
    air = [f for f in flows if stamp_s(f) - epoch < t_end]
    stamps = [to_ns(f.header.stamp) for f in air]
    res["flow"] = {
        "n": len(air), "failed": sum(1 for f in air if f.status == 2),
        "repeated_stamps": len(stamps) - len(set(stamps)),
        "max_abs_wz": round(max((abs(f.w.z) for f in air if f.status != 2), default=0.0), 3),
    }
    status = messages(mc, "rig/controller/status")
    ages = sorted(s.flow_age * 1e3 for s in status if s.phase in ("hover", "landing") and math.isfinite(s.flow_age)
                  and (t_land is None or stamp_s(s) - epoch >= t_land - 1.0))
    if ages:
        res["flow_age_ms"] = {"p50": round(ages[len(ages) // 2], 1), "p90": round(ages[int(0.9 * (len(ages) - 1))], 1),
                              "max": round(ages[-1], 1)}
    return res


TOUCHDOWN_LOG = re.compile(r"touchdown at t = [-\d.]+ s, relative velocity \([-\d.e]+, [-\d.e]+, ([-\d.e]+)\)")


def plant_log_touchdown_speed(log: Path) -> float | None:
    """(m/s) relative vertical speed of the plant's first touchdown event in its log, None without one."""
    try:
        match = TOUCHDOWN_LOG.search(log.read_text(errors="replace"))
    except OSError:
        return None
    return float(match.group(1)) if match else None


def odom_touchdown_speed(vehicle: list[Any], deck: list[Any], gear_height: float) -> float | None:
    """(m/s) relative vertical speed (vehicle minus deck, NED: > 0 closing) at the last odometry sample
    before the height first reaches the gear height; None if it never does."""
    from rig.record.analysis import height_series, odom_series

    hs, vs, ds = height_series(vehicle, deck), odom_series(vehicle), odom_series(deck)
    if not len(hs.t) or not len(ds.t):
        return None
    down = np.flatnonzero(hs.values[:, 0] <= gear_height + 1e-3)
    if not len(down) or down[0] == 0:
        return None
    i = int(down[0]) - 1
    return float(vs.values[i, 5] - np.interp(vs.t[i], ds.t, ds.values[:, 5]))


def fmt(v: Any, spec: str = ".3f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def line(i: int, r: dict[str, Any]) -> str:
    fa = r.get("final_approach", {})
    fs = "; ".join(f"{f['t']:.1f}s {f['reason']}" for f in r["failsafes"]) or "none"
    if len(r.get("failsafes_logged", [])) != len(r["failsafes"]):
        fs += f" (controller log: {'; '.join(r['failsafes_logged']) or 'none'})"
    tools = " ".join(f"{t['tool']}:{t['rc']}" for t in r.get("tools", []))
    age = r.get("flow_age_ms", {})
    src = (f" (from the {r['touchdown_from']}: no contact recorded)" if r.get("touchdown_from")
           else f" (odometry {fmt(r.get('touchdown_speed_odom'))})")
    return (f"  run {i}: touchdown {fmt(r['touchdown_speed'])} m/s{src} | final approach h_est {fmt(fa.get('h_est'))} "
            f"true {fmt(fa.get('h_true'))} tau {fmt(fa.get('tau'))} | flow failed {r['flow']['failed']} "
            f"repeated {r['flow']['repeated_stamps']} max|wz| {r['flow']['max_abs_wz']:.2f} | age p90 "
            f"{fmt(age.get('p90'), '.0f')} max {fmt(age.get('max'), '.0f')} ms | failsafe: {fs}"
            + (f" | tools {tools}" if tools else ""))


def med(xs: list[float]) -> float | None:
    return float(np.median(xs)) if xs else None


def table(results: dict[str, list[dict[str, Any]]]) -> str:
    rows = [f"{'condition':<14} {'runs':>4} {'no start':>8} {'<=0.3':>6} {'min':>6} {'median':>6} {'max':>6} "
            f"{'failsafes':>9} {'final h':>7} {'tau ms':>6} {'age p90':>7}"]
    for cond, all_runs in results.items():
        rs = [r for r in all_runs if "error" not in r]  # a rig that did not start landed nothing
        sp = [r["touchdown_speed"] for r in rs if r["touchdown_speed"] is not None]
        good = sum(1 for r in rs if r["touchdown_speed"] is not None and r["touchdown_speed"] <= SAFE_SPEED)
        fh = [r["final_approach"]["h_true"] for r in rs if "final_approach" in r]
        tau = [r["final_approach"]["tau"] * 1e3 for r in rs if "tau" in r.get("final_approach", {})]
        age = [r["flow_age_ms"]["p90"] for r in rs if "flow_age_ms" in r]
        n_fs = sum(max(len(r["failsafes"]), len(r.get("failsafes_logged", []))) for r in rs)
        rows.append(f"{cond:<14} {len(rs):>4} {len(all_runs) - len(rs):>8} {good:>3}/{len(rs):<2} "
                    f"{fmt(min(sp) if sp else None):>6} {fmt(med(sp)):>6} {fmt(max(sp) if sp else None):>6} "
                    f"{n_fs:>9} {fmt(med(fh), '.2f'):>7} {fmt(med(tau), '.0f'):>6} "
                    f"{fmt(med(age), '.0f'):>7}")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--hogs", default="0,1,2", help="comma-separated hog counts, one condition each")
    ap.add_argument("--tools", action="store_true", help="start rig top/echo/cmd during a hover")
    ap.add_argument("--land-at", type=float, default=14.0, help="with --tools: scenario.land_at (s)")
    ap.add_argument("--tools-at", type=float, default=8.0, help="with --tools: when the tools start (s)")
    ap.add_argument("--duration", type=float, default=60.0, help="run.duration (s), the longest a run may take")
    ap.add_argument("--startup-timeout", type=float, default=60.0, help="run.startup_timeout (s)")
    ap.add_argument("--out", default="runs/rt-landing")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="config override passed to rig up (repeatable)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    counts = [int(x) for x in args.hogs.split(",") if x.strip()]
    results: dict[str, list[dict[str, Any]]] = {}
    t0 = time.perf_counter()
    sum(range(3 * 10**7))
    speed = time.perf_counter() - t0
    print(f"machine: sum(range(3*10**7)) {speed:.2f} s")
    for hogs in counts:
        cond = f"hogs{hogs}" + ("-tools" if args.tools else "")
        print(f"{cond}:", flush=True)
        results[cond] = []
        for i in range(args.runs):
            try:
                r = one_run(out / cond / f"run{i}", hogs, args.tools, args.sets, args)
            except Exception as exc:  # a run that did not finish is a result too
                r = {"out": str(out / cond / f"run{i}"), "error": repr(exc), "touchdown_speed": None,
                     "failsafes": [], "flow": {"failed": 0, "repeated_stamps": 0, "max_abs_wz": 0.0}}
                print(f"  run {i}: ERROR {exc!r}", flush=True)
            else:
                print(line(i, r), flush=True)
            results[cond].append(r)
    print()
    print(table(results))
    (out / "results.json").write_text(json.dumps({"sum_range_s": round(speed, 2), "conditions": results}, indent=1))
    print(f"\n{out / 'results.json'}")
    bad = [r for rs in results.values() for r in rs
           if r["touchdown_speed"] is None or r["touchdown_speed"] > SAFE_SPEED]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
