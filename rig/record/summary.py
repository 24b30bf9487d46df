"""summary.json of a run, computed from the recording alone."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from protocol.topics import CONTROLLER_STATUS, DECK_ODOM, FLOW, VEHICLE_CONTACT, VEHICLE_ODOM
from rig.record.analysis import (
    Series,
    fit_decay_rate,
    height_series,
    messages_of,
    odom_series,
    relative_position,
    stamp_s,
)
from rig.record.disk_space import STOPPED_METADATA
from rig.runtime.validation import content_reason, limits_from_config


def predicted_alpha(cfg: dict[str, Any]) -> float:
    """Decay rate of h under eq 25 with a constant disturbance: alpha = omega* + Delta_z/(m k) (eq 29)."""
    lc = cfg["controller"]["landing"]
    m_, k = cfg["vehicle"]["mass"], lc["k"]
    return lc["omega_star"] + cfg["vehicle"]["disturbance"][2] / (m_ * k) if k > 0 else float("nan")


def landing_window(status: list[Any]) -> tuple[float, float] | None:
    t0 = next((stamp_s(s) for s in status if s.phase == "landing"), None)
    if t0 is None:
        return None
    t1 = next((stamp_s(s) for s in status if stamp_s(s) > t0 and s.phase != "landing"), None)
    return t0, (t1 if t1 is not None else stamp_s(status[-1]))


SUMMARY_TOPICS = (VEHICLE_ODOM, DECK_ODOM, CONTROLLER_STATUS, VEHICLE_CONTACT, FLOW)  # what summarize reads


def summarize(mcap_path: Path, cfg: dict[str, Any], got: dict[str, list[Any]] | None = None) -> dict[str, Any]:
    """got: the SUMMARY_TOPICS' messages when the caller has read them already (messages_of)."""
    if not mcap_path.exists():
        return {"error": f"no recording at {mcap_path}"}
    epoch = cfg["run"].get("epoch_ns", 0) / 1e9  # report scenario time (0 at the start of the run)
    # Only what is stamped within the run and what the rig's subscribers would take (the runtime's
    # content checks: finite, in range): a fuzzer's or a stray publisher's messages (the recorder keeps
    # every payload on the wire), stamped far away or holding a vehicle 100 km below the deck, do not
    # make a touchdown or a phase.
    lo, hi = epoch - 60.0, epoch + float(cfg["run"]["duration"]) + 60.0
    lim = limits_from_config(cfg)

    if got is None:  # one pass over the file for every topic the summary reads
        got = messages_of(mcap_path, SUMMARY_TOPICS)

    def read(topic: str) -> list[Any]:
        return [x for x in got[topic] if lo <= stamp_s(x) <= hi and content_reason(topic, x, lim) is None]

    vehicle = read(VEHICLE_ODOM)
    deck = read(DECK_ODOM)
    status = read(CONTROLLER_STATUS)
    contact = read(VEHICLE_CONTACT)
    out: dict[str, Any] = {"counts": {"vehicle_odom": len(vehicle), "deck_odom": len(deck),
                                      "controller_status": len(status), "flow": len(read(FLOW))}}
    out["recording"] = recording_state(mcap_path, epoch)
    h = height_series(vehicle, deck)
    touch = next((c for c in contact if c.in_contact), None)
    out["touchdown"] = None
    safe = float(cfg["scenario"]["safe_touchdown_speed"])
    out["hard_landing"] = None  # no touchdown: neither
    if touch is not None:
        rv = touch.relative_velocity
        out["touchdown"] = {"time_s": stamp_s(touch) - epoch, "vertical_speed": rv.z,
                            "lateral_speed": math.hypot(rv.x, rv.y), "height": touch.height, "source": "contact"}
    else:  # the contact message is not in the recording (a recorder starved on a loaded machine)
        out["touchdown"] = touchdown_from_odometry(vehicle, deck, h, float(cfg["vehicle"]["gear_height"]), epoch)
    if out["touchdown"] is not None:
        hard = abs(out["touchdown"]["vertical_speed"]) > safe
        out["touchdown"].update(safe_speed=safe, hard=hard)
        out["hard_landing"] = hard
        out["touchdown"].update(after_touchdown(h, float(cfg["vehicle"]["gear_height"]),
                                                out["touchdown"]["time_s"] + epoch))
    if status:
        last = status[-1]
        landing = [s for s in status if s.phase == "landing"]
        ref = landing[-1] if landing else last
        out["gain_condition"] = {"k": ref.k, "k_min": ref.k_min, "margin": ref.gain_margin,
                                 "holds": bool(ref.gain_margin > 1.0)}
        out["phases"] = _phase_changes(status, epoch)
        out["failsafe"] = failsafe_episodes(status, epoch)
        out["final_phase"] = last.phase
    win = landing_window(status) if status else None
    if win is not None and len(h.t):
        t0, t1 = win
        lo, hi = cfg["scenario"]["fit_heights"]
        hv = h.values[:, 0]
        sel = (h.t >= t0) & (h.t <= t1) & (hv >= lo) & (hv <= hi)
        ts = h.t[sel]
        rate = fit_decay_rate(ts, hv[sel]) if sel.sum() > 3 else None
        out["landing"] = {"start_s": t0 - epoch, "end_s": t1 - epoch, "decay_rate": rate,
                          "alpha_predicted": predicted_alpha(cfg),
                          "decay_rate_error": (rate - predicted_alpha(cfg)) / predicted_alpha(cfg)
                          if rate is not None else None,
                          "fit_heights_m": [lo, hi],
                          "fit_window_s": [float(ts[0]) - epoch, float(ts[-1]) - epoch] if sel.any() else None}
    if status and len(vehicle) and len(deck):
        rel = relative_position(vehicle, deck)
        ts = np.array([stamp_s(s) for s in status])
        est = np.array([[s.position_estimate.x, s.position_estimate.y, s.position_estimate.z] for s in status])
        truth = np.column_stack([np.interp(ts, rel.t, rel.values[:, i]) for i in range(3)])
        active = np.array([s.phase in ("hover", "landing") for s in status])
        if active.any():
            err = np.linalg.norm(est[active] - truth[active], axis=1)
            out["position_estimate"] = {"max_error_m": float(err.max()), "rms_error_m": float(np.sqrt((err**2).mean()))}
    return out


def recording_state(mcap_path: Path, epoch: float) -> dict[str, Any]:
    """{"complete": True}, or when the recorder stopped early (a full disk: its STOPPED_METADATA record)
    the time (s of scenario time) and the reason. Read from the file's summary section alone; a file
    without one (a killed recorder, a write that failed) is {"complete": None}: not known here."""
    from mcap.reader import make_reader
    from mcap.writer import MCAP0_MAGIC


    try:
        with open(mcap_path, "rb") as f:
            f.seek(-len(MCAP0_MAGIC), 2)
            if f.read() != MCAP0_MAGIC:
                return {"complete": None, "reason": "the file is not finished (no summary section)"}
            f.seek(0)
            found = [md for md in make_reader(f).iter_metadata() if md.name == STOPPED_METADATA]
    except Exception as exc:
        return {"complete": None, "reason": f"the file's summary section could not be read: {exc}"}
    if not found:
        return {"complete": True}
    md = found[0].metadata
    return {"complete": False, "stopped_s": int(md["stamp_ns"]) / 1e9 - epoch, "reason": md["reason"]}


def touchdown_from_odometry(vehicle: list[Any], deck: list[Any], hs: Series, gear: float,
                            epoch: float) -> dict[str, Any] | None:
    """The first touchdown as the odometry shows it: the first sample with the gear on the deck (h within
    5 mm of the gear height), and the relative velocity of the sample before it (on contact the plant
    takes the deck's velocity). hs: height_series(vehicle, deck)."""
    vs, ds = odom_series(vehicle), odom_series(deck)
    if len(vs.t) < 2 or len(ds.t) == 0:
        return None
    h = hs.values[:, 0]
    on = np.flatnonzero(h <= gear + 0.005)
    if not len(on) or on[0] == 0:
        return None
    i = int(on[0]) - 1
    rel = vs.values[i, 3:6] - np.array([np.interp(vs.t[i], ds.t, ds.values[:, k]) for k in (3, 4, 5)])
    return {"time_s": float(vs.t[on[0]]) - epoch, "vertical_speed": float(rel[2]),
            "lateral_speed": float(math.hypot(rel[0], rel[1])), "height": float(h[on[0]]),
            "source": "odometry (no contact message in the recording)",
            "sample_before_s": float(vs.t[on[0]] - vs.t[i])}


LEFT_DECK = 0.1  # (m) the gear this far above the deck at the end of a run that touched down: it left


def after_touchdown(h: Series, gear: float, t_touch: float) -> dict[str, Any]:
    """The gear's height above the deck after the touchdown, from the odometry's height series h (none
    on hardware): the highest and the last; left_deck when the run ended with the vehicle off the deck
    again (a failsafe that climbed away, a bounce)."""
    after = h.values[h.t > t_touch, 0] - gear
    if not len(after):
        return {}
    return {"max_gear_height_after_m": float(after.max()), "end_gear_height_m": float(after[-1]),
            "left_deck": bool(after[-1] > LEFT_DECK)}


def failsafe_episodes(status: list[Any], epoch: float) -> list[dict[str, Any]]:
    """Each stretch of controller steps in a failsafe phase: start, end (first step out of it, or the
    last step of the run while still in it), the alarm that started it and the height estimate then."""
    episodes: list[dict[str, Any]] = []
    cur: dict[str, Any] | None = None
    for s in status:
        if s.phase.startswith("failsafe"):
            if cur is None:
                cur = {"start_s": stamp_s(s) - epoch, "end_s": None, "reason": s.alarm, "phase": s.phase,
                       "height_estimate_m": -s.position_estimate.z}
                episodes.append(cur)
        elif cur is not None:
            cur["end_s"], cur["ended_in"] = stamp_s(s) - epoch, s.phase
            cur = None
    if cur is not None:
        cur["end_s"], cur["ended_in"] = stamp_s(status[-1]) - epoch, None  # still in failsafe at the end
    return episodes


def problems(summary: dict[str, Any]) -> list[str]:
    """What makes a run that ran to its end a failure anyway: a hard landing, a vehicle that left the
    deck again after its touchdown, or a recording that stopped early (a full disk)."""
    td = summary.get("touchdown")
    found = []
    rec = summary.get("recording") or {}
    if rec.get("complete") is False:
        found.append(f"{RECORDING_STOPPED} at {rec['stopped_s']:.2f} s ({rec['reason']}): what came after is "
                     "not in the recording, and this summary covers only what is")
    if td and td.get("hard"):
        found.append(f"hard landing: touched down at {abs(td['vertical_speed']):.2f} m/s relative to the deck "
                     f"(safe: {td['safe_speed']:.2f} m/s, scenario.safe_touchdown_speed) at {td['time_s']:.2f} s")
    if td and td.get("left_deck"):
        found.append(f"left the deck after the touchdown at {td['time_s']:.2f} s: the gear "
                     f"{td['end_gear_height_m']:.2f} m above it at the end of the run "
                     f"(highest {td['max_gear_height_after_m']:.2f} m)")
    return found


RECORDING_STOPPED = "recording stopped"  # how a problem of the recording begins (rig up's exit status 4)


def apply_verdict(path: Path, summary: dict[str, Any] | None = None) -> dict[str, Any]:
    """Fold the landing verdict into the supervisor's `run` block of summary.json: a hard landing makes
    run.ok false and is listed in run.problems (run.errors stay the supervisor's own). summary: the
    supervisor's, when it could not write the file (a full disk); then the file is not written either."""
    import json

    if summary is None:
        summary = json.loads(path.read_text())
    else:
        path = None  # type: ignore[assignment]
    found = problems(summary)
    run = summary.setdefault("run", {})
    run["problems"] = found
    if found:
        run["ok"] = False
    if path is not None:
        try:
            path.write_text(json.dumps(summary, indent=2, sort_keys=True, default=str))
        except OSError as exc:
            run.setdefault("errors", []).append(f"could not write {path}: {exc}")
    return summary


def _phase_changes(status: list[Any], epoch: float) -> list[dict[str, Any]]:
    changes = []
    prev = None
    for s in status:
        if s.phase != prev:
            changes.append({"t": stamp_s(s) - epoch, "phase": s.phase, "alarm": s.alarm})
            prev = s.phase
    return changes
