"""fig3: the experiment of Section VI (Fig 3): hover with controller (8), then landing with (25).

Timeline (scenario time): 0-140 s hover with eq 8 over a pad that moves laterally from 0 to 100 s
(x: 0.4 m sine at 0.04 Hz, y: a 1.5 m constant-velocity leg) and vertically from 100 s on
(0.1 m at 0.2 Hz, eq 22, kept during the landing as in the paper); from 140 s the landing of eq 25
with w_d = (0, 0, 0.1) (omega* = 0.1 1/s) and pure eq 25 (no final approach), until touchdown or
200 s. The controller runs at 15 Hz and rig/flow reaches it `--latency` ms late (link
rig/flow@controller). Flow: oracle with noise (flow.noise, default 0.02 1/s) at 30 Hz, or vision with
--vision. A second run (skipped with --no-compare) repeats it without latency with the controller
and the flow at 120 Hz.

The y bias. The paper's relative position y - y_G settles near -1 m "due to an initial bias of the
inertial measurements in y-direction that has been compensated by the integral term". On the
X4-flyer an accelerometer bias b_y tilts the attitude estimate, so the attitude loop holds the
vehicle tilted by about b_y / g when it believes it is level: a constant lateral force of about
m b_y on the translational dynamics, i.e. a constant Delta_y of eq 2. The rig's attitude loop runs
on the true attitude (the plant's inner loop) and the oracle flow uses no IMU, so a bias in
vehicle.imu would change nothing here; a gyro bias in the vision derotation (eq 6) would instead be
a constant flow offset, which the PI of eq 8 would turn into a steady drift, not an offset that
settles. The experiment is therefore modelled as the constant lateral disturbance
Delta_y = -k_I dy / h0 (vehicle.disturbance y): the integral of eq 8 settles at
k_I int w_y = Delta_y (eq 18 with delta_1 -> 0), i.e. int w_y = (y - y0) / h, so the vehicle
settles dy (default 1 m) to the -y side of the pad, and so does the eq 34 estimate.

Summary: the oscillation found during the landing by the offline detector (rig.experiments.
oscillation), the delay-margin prediction (rig.experiments.theory), the de Croon detector of the
controller (status), and the rebounds of h (Theorem 4.1 allows h' to change sign at most once).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from protocol.topics import CONTROLLER_STATUS, DECK_ODOM, FLOW, VEHICLE_CONTACT, VEHICLE_ODOM
from rig.experiments import common_args, run_rig
from rig.experiments.common import experiment_config, pyplot, write_json
from rig.experiments.oscillation import DetectorSettings, Onset, detect_in_recording, detect_onset
from rig.experiments.theory import predicted_onset_height, predicted_oscillation_hz, total_delay
from rig.record.analysis import height_series, messages, relative_position, stamp_s
from rig.record.summary import failsafe_episodes

LAND_AT = 140.0  # (s) start of the landing (paper: from 140 s)
LATERAL_STOP = 100.0  # (s) the pad moves laterally until 100 s
VERTICAL_START = 100.0  # (s) then vertically
H0 = 2.0  # (m) hover height
BASE = [
    f"vehicle.initial_position=[0.0, 0.0, {-H0}]",
    "deck.lateral=[{axis=\"x\", amplitude=0.4, frequency_hz=0.04, phase=0.0, start=5.0, stop=95.0, ramp=5.0},"
    " {axis=\"y\", velocity=0.05, start=40.0, stop=70.0, ramp=3.0}]",
    f"deck.vertical=[{{amplitude=0.1, frequency_hz=0.2, phase=0.0, start={VERTICAL_START}, ramp=3.0}}]",
    "flow.mode=oracle", "flow.noise=0.02", "flow.rate_hz=30",
    "controller.rate_hz=15", "controller.landing.omega_star=0.1", "controller.landing.final_height=0.0",
    "controller.oscillation.enabled=true",
    f"scenario.land_at={LAND_AT}", "scenario.stop_after_touchdown=1.0", "run.duration=200",
]
COMPARE_RATE = 120.0  # (Hz) controller and flow rate of the comparison run


def y_disturbance(ki: float, dy: float, h0: float) -> float:
    """Delta_y (N) whose compensation by the integral of eq 8 leaves the vehicle dy (m) to -y (eq 18)."""
    return -ki * dy / h0


def configure(args: argparse.Namespace, latency_ms: float, rate_hz: float, flow_hz: float) -> dict[str, Any]:
    sets = [*BASE, f"controller.rate_hz={rate_hz!r}", f"flow.rate_hz={flow_hz!r}", f"camera.rate_hz={flow_hz!r}",
            f"flow.noise={args.noise!r}", f"flow.mode={'vision' if args.vision else 'oracle'}"]
    if args.gain is not None:
        sets.append(f"controller.landing.k={args.gain!r}")
    if args.omega_star is not None:
        sets.append(f"controller.landing.omega_star={args.omega_star!r}")
    cfg = experiment_config(sets, args.sets, args.clock)
    if not any(s.startswith("vehicle.disturbance") for s in args.sets):
        dz = cfg["vehicle"]["disturbance"]
        cfg["vehicle"]["disturbance"] = [dz[0], y_disturbance(cfg["controller"]["hover"]["ki"], args.y_offset, H0),
                                         dz[2]]
    if latency_ms > 0:
        cfg["links"] = [*cfg["links"], {"topic": FLOW, "subscriber": "controller", "latency_ms": latency_ms,
                                        "jitter_ms": 0.0, "drop": 0.0, "rate_hz": 0.0, "rate_mode": "decimate"}]
    return cfg


def rebounds(t: np.ndarray, h: np.ndarray, delta: float = 0.02, smooth_s: float = 0.5) -> tuple[int, float]:
    """Times h (smoothed over smooth_s) climbs more than delta (m) above its running minimum, and the
    largest such climb (m). Theorem 4.1: h' changes sign at most once, so an ideal landing has 0."""
    if len(t) < 3:
        return 0, 0.0
    from rig.experiments.oscillation import moving_average

    dt = float(np.median(np.diff(t)))
    hs = moving_average(h, max(1, round(smooth_s / dt)))
    count, rising = 0, False
    lo = hi = float(hs[0])
    climb = 0.0
    for x in hs:
        if not rising:
            lo = min(lo, x)
            if x > lo + delta:
                count, rising, hi = count + 1, True, x
        else:
            hi = max(hi, x)
            climb = max(climb, x - lo)
            if x < hi - delta:
                rising, lo = False, x
    return count, float(climb)


def predicted_lateral_onset_height(cfg: dict[str, Any], latency_ms: float) -> float:
    """Delay margin of the lateral eq 8 in landing (docs/theory.md T12): m v' = -(k_P / h) v(t - tau_lat)
    gives h*_lat = 2 k_P tau_lat / (pi m), with tau_lat = tau + 2 zeta / omega_n (the rigid plant's
    attitude loop must tilt the thrust first; its low-frequency lag). A rough guide only: at the
    frequencies involved the attitude loop is not a pure delay."""
    v = cfg["vehicle"]
    frame = cfg["camera"]["rate_hz"] if cfg["flow"]["mode"] == "vision" else None
    tau = total_delay(latency_ms / 1e3, cfg["controller"]["rate_hz"], frame)
    if v["model"] == "rigid":
        tau += 2.0 * v["attitude_zeta"] / v["attitude_wn"]
    return 2.0 * cfg["controller"]["hover"]["kp"] * tau / (math.pi * v["mass"])  # T12


def lateral_onset(rel: Any, hs: Any, sig: Any) -> Onset | None:
    """The same detector on the lateral divergence |v_xy - v_G,xy| / h of the landing segment."""
    if sig is None or len(sig.t) < 16:
        return None
    sel = (rel.t >= sig.t[0]) & (rel.t <= sig.t[-1])
    t = rel.t[sel]
    if len(t) < 16:
        return None
    h = hs.values[sel, 0]
    dxy = np.gradient(rel.values[sel, :2], t, axis=0)  # relative lateral velocity
    return detect_onset(t, h, dxy[:, 1] / np.maximum(h, 1e-9), DetectorSettings())


def lateral_excursion(rel: Any, sig: Any) -> float | None:
    """max |xi~_xy(t) - xi~_xy(landing start)| (m) during the landing segment."""
    if sig is None or len(sig.t) == 0:
        return None
    sel = (rel.t >= sig.t[0]) & (rel.t <= sig.t[-1])
    if not sel.any():
        return None
    xy = rel.values[sel, :2]
    return float(np.linalg.norm(xy - xy[0], axis=1).max())


def analyse(out: Path, cfg: dict[str, Any], latency_ms: float) -> dict[str, Any]:
    rec = out / "rig.mcap"
    vehicle, deck = messages(rec, VEHICLE_ODOM), messages(rec, DECK_ODOM)
    status = messages(rec, CONTROLLER_STATUS)
    rel = relative_position(vehicle, deck)
    hs = height_series(vehicle, deck)
    c = cfg["controller"]
    rate, k = c["rate_hz"], c["landing"]["k"]
    frame = cfg["camera"]["rate_hz"] if cfg["flow"]["mode"] == "vision" else None
    onset, sig = detect_in_recording(rec, min_height=cfg["vehicle"]["gear_height"] + 0.005)
    lateral = lateral_onset(rel, hs, sig)
    ts = np.array([stamp_s(s) for s in status])
    est = np.array([[s.position_estimate.x, s.position_estimate.y, s.position_estimate.z] for s in status])
    settle = (ts >= LAND_AT - 20.0) & (ts < LAND_AT)
    tail = (rel.t >= LAND_AT - 20.0) & (rel.t < LAND_AT)
    landing = [s for s in status if s.phase == "landing"]
    online = next((s for s in landing if s.oscillation_detected), None)
    touch = [x for x in messages(rec, VEHICLE_CONTACT) if x.in_contact]
    n_reb, climb = rebounds(sig.t, sig.h) if sig is not None else (0, 0.0)
    flow_ages = [s.flow_age for s in landing if math.isfinite(s.flow_age)]
    result: dict[str, Any] = {
        "latency_ms": latency_ms, "rate_hz": rate, "flow_hz": cfg["flow"]["rate_hz"], "k": k,
        "omega_star": c["landing"]["omega_star"], "flow_mode": cfg["flow"]["mode"], "noise": cfg["flow"]["noise"],
        "disturbance_y": cfg["vehicle"]["disturbance"][1],
        "relative_y_before_landing": float(rel.values[tail, 1].mean()) if tail.any() else None,
        "estimate_y_before_landing": float(est[settle, 1].mean()) if settle.any() else None,
        "flow_age_ms": 1e3 * float(np.median(flow_ages)) if flow_ages else None,
        "predicted_onset_height": predicted_onset_height(k, latency_ms / 1e3, rate, frame),
        "predicted_oscillation_hz": predicted_oscillation_hz(latency_ms / 1e3, rate, frame),
        "onset": onset.as_dict() if onset is not None else None,
        "lateral_onset": lateral.as_dict() if lateral is not None else None,
        "predicted_lateral_onset_height": predicted_lateral_onset_height(cfg, latency_ms),
        "max_lateral_excursion_m": lateral_excursion(rel, sig),
        "online_detection": None if online is None else {
            "time_s": stamp_s(online), "height_m": float(np.interp(stamp_s(online), hs.t, hs.values[:, 0])),
            "metric": online.oscillation_metric},
        "rebounds": n_reb, "max_climb_m": climb,
        "touchdown_s": stamp_s(touch[0]) if touch else None,
        "touchdown_vertical_speed": touch[0].relative_velocity.z if touch else None,
        "hard_landing": bool(abs(touch[0].relative_velocity.z) > cfg["scenario"]["safe_touchdown_speed"])
        if touch else None,
        "failsafe_episodes": failsafe_episodes(status, 0.0),
        "landing_end_s": sig.end if sig is not None else None,
        "gain_margin_eq26": landing[-1].gain_margin if landing else None,
    }
    result["_series"] = {"rel": rel, "h": hs, "ts": ts, "est": est, "onset": onset, "sig": sig}
    return result


def plot(path: Path, main: dict[str, Any], comp: dict[str, Any] | None) -> None:
    plt = pyplot()
    s = main["_series"]
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    labels = ("x - x_G (m)", "y - y_G (m)")
    for i, ax in enumerate(axes[:2]):
        ax.plot(s["rel"].t, s["rel"].values[:, i], label="truth")
        ax.plot(s["ts"], s["est"][:, i], "--", label="estimate, eq 34")
        ax.set_ylabel(labels[i])
    axes[1].axhline(-main_y_offset(main), color="r", lw=0.8, ls=":", label="-dy (bias compensated)")
    axes[2].plot(s["h"].t, s["h"].values[:, 0], label=f"h, {main['latency_ms']:g} ms, {main['rate_hz']:g} Hz")
    axes[2].plot(s["ts"], -s["est"][:, 2], "--", lw=0.8, label="gamma h0, eq 35")
    if comp is not None:
        cs = comp["_series"]
        axes[2].plot(cs["h"].t, cs["h"].values[:, 0], color="0.5", lw=0.8,
                     label=f"h, {comp['latency_ms']:g} ms, {comp['rate_hz']:g} Hz")
    axes[2].set_ylabel("height h (m)")
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.axvspan(0.0, LATERAL_STOP, color="0.95", zorder=0)
        ax.axvline(VERTICAL_START, color="k", lw=0.8, ls="--")
        ax.axvline(LAND_AT, color="k", lw=0.8)
        on = main["onset"]
        if on and on["detected"]:
            ax.axvline(on["time_s"], color="r", lw=0.8, ls="--")
        ax.legend(fontsize=7, loc="lower left")
    top = axes[0].get_ylim()[1]
    axes[0].text(2, top, "pad moves laterally", va="top", fontsize=8)
    axes[0].text(VERTICAL_START + 1, top, "vertically", va="top", fontsize=8)
    axes[0].text(LAND_AT + 1, top, "landing (eq 25)", va="top", fontsize=8)
    axes[0].set_title("Hover (eq 8) and landing (eq 25) on a moving pad (paper Fig 3)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main_y_offset(result: dict[str, Any]) -> float:
    return float(result.get("_y_offset", 1.0))


def plot_landing(path: Path, main: dict[str, Any], comp: dict[str, Any] | None) -> None:
    plt = pyplot()
    fig, (a1, a2, a3) = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    for res, color in ((main, "C0"), (comp, "0.5")):
        if res is None or res["_series"]["sig"] is None:
            continue
        sig = res["_series"]["sig"]
        lab = f"{res['latency_ms']:g} ms, {res['rate_hz']:g} Hz"
        a1.plot(sig.t, sig.h, color=color, label=lab)
        a2.plot(sig.t, sig.w, color=color, lw=0.7, label=lab)
        on = res["_series"]["onset"]
        if on is not None:
            a3.semilogy(on.t, np.maximum(on.envelope, 1e-6), color=color, label=f"envelope, {lab}")
            a3.axhline(on.threshold, color=color, ls=":", lw=0.8)
            if on.detected:
                for ax in (a1, a2, a3):
                    ax.axvline(on.time, color=color, ls="--", lw=0.8)
    a1.axhline(main["predicted_onset_height"], color="r", ls=":",
               label=f"h* = 2 k tau / pi = {main['predicted_onset_height']:.2f} m")
    a1.set_ylabel("height h (m)")
    a1.legend(fontsize=8)
    a1.set_title("Landing: oscillation onset (dashed: detector)")
    a2.axhline(main["omega_star"], color="r", ls=":", label="omega*")
    a2.set_ylabel("true w_z = -h'/h (1/s)")
    a2.set_ylim(-1.0, 1.5)
    a2.legend(fontsize=8)
    a3.set_ylabel("detector envelope (1/s)")
    a3.set_xlabel("time (s)")
    a3.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def describe(r: dict[str, Any]) -> str:
    on = r["onset"]
    head = f"{r['latency_ms']:g} ms latency, {r['rate_hz']:g} Hz: "
    if on and on["detected"]:
        osc = (f"oscillation from h = {on['height_m']:.3f} m (t = {on['time_s']:.1f} s) at {on['frequency_hz']:.2f} Hz "
               f"(predicted h* = {r['predicted_onset_height']:.3f} m, f* = {r['predicted_oscillation_hz']:.2f} Hz)")
    else:
        osc = f"no oscillation detected (predicted h* = {r['predicted_onset_height']:.3f} m)"
    td = "no touchdown"
    if r["touchdown_s"] is not None:
        td = (f"touchdown at {r['touchdown_s']:.1f} s, {abs(r['touchdown_vertical_speed']):.3f} m/s"
              + (" (HARD LANDING)" if r["hard_landing"] else ""))
    if r["failsafe_episodes"]:
        td += f"; {len(r['failsafe_episodes'])} failsafe episode(s) ({r['failsafe_episodes'][0]['reason']})"
    lat = r["lateral_onset"]
    lat_text = (f"lateral (eq 8) oscillation from h = {lat['height_m']:.3f} m" if lat and lat["detected"]
                else "no lateral oscillation")
    return (f"{head}{osc}; {r['rebounds']} rebounds of h (max climb {r['max_climb_m']:.3f} m); {lat_text} "
            f"(rough guide h*_lat = {r['predicted_lateral_onset_height']:.3f} m); {td}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="rig experiment fig3", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    common_args(ap)
    ap.add_argument("--latency", type=float, default=100.0, metavar="MS", help="latency of rig/flow to the controller")
    ap.add_argument("--rate", type=float, default=15.0, help="controller rate (Hz)")
    ap.add_argument("--gain", type=float, default=None, help="k of eq 25 (default controller.landing.k)")
    ap.add_argument("--omega-star", type=float, default=None, help="omega* (default 0.1, the experiment's)")
    ap.add_argument("--noise", type=float, default=0.02, help="oracle flow noise std (1/s)")
    ap.add_argument("--y-offset", type=float, default=1.0, help="dy (m): lateral offset left by the y bias")
    ap.add_argument("--vision", action="store_true", help="flow.mode=vision (needs the vision estimator)")
    ap.add_argument("--final-on-oscillation", action="store_true",
                    help="controller.oscillation.trigger_final: the de Croon detector starts the final approach")
    ap.add_argument("--no-compare", dest="compare", action="store_false",
                    help="skip the comparison run (no latency, controller and flow at 120 Hz)")
    args = ap.parse_args(argv)
    if args.vision and importlib.util.find_spec("services.flow_estimator.vision_node") is None:
        raise SystemExit("--vision: services/flow_estimator/vision_node.py is not available yet")
    out = Path(args.out)
    runs: list[tuple[str, float, float, float]] = [("latency", args.latency, args.rate, 30.0)]
    if args.compare:
        runs.append(("compare", 0.0, COMPARE_RATE, COMPARE_RATE))
    results: dict[str, dict[str, Any]] = {}
    summaries: dict[str, Any] = {}
    for name, lat, rate, flow_hz in runs:
        cfg = configure(args, lat, rate, flow_hz)
        if args.final_on_oscillation:
            cfg["controller"]["oscillation"]["trigger_final"] = True
        if (out / name / "config.resolved.json").exists():  # a previous run here: the recorder never
            shutil.rmtree(out / name)  # overwrites rig.mcap, so start from an empty folder
        summaries[name] = run_rig(cfg, out / name, args.in_process)
        results[name] = analyse(out / name, cfg, lat)
        results[name]["_y_offset"] = args.y_offset
    main_r, comp_r = results["latency"], results.get("compare")
    plot(out / "fig3.png", main_r, comp_r)
    plot_landing(out / "fig3_landing.png", main_r, comp_r)
    clean = {name: {k: v for k, v in r.items() if not k.startswith("_")} for name, r in results.items()}
    write_json(out / "summary.json", {"fig3": clean, "runs": {n: s.get("run") for n, s in summaries.items()}})
    for name in clean:
        print(f"fig3 {name}: {describe(results[name])}")
    yb = main_r["relative_y_before_landing"]
    print(f"fig3: y - y_G before landing {yb:.3f} m (estimate eq 34 {main_r['estimate_y_before_landing']:.3f} m), "
          f"Delta_y = {main_r['disturbance_y']:.3f} N")
    print(f"figures: {out / 'fig3.png'}, {out / 'fig3_landing.png'}")
    return 0
