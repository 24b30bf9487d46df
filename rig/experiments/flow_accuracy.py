"""Accuracy and cost of the vision flow estimate w (eq 6) on rendered sequences.

Scripted trajectories (services/camera_renderer/trajectory.py) are rendered at 320x240, 30 Hz
(Renderer defaults: 30 deg horizontal field of view, defocus sigma 1 px, noise 1 grey level) over
the seeded random board and over two photographs (rig/experiments/textures/: astronaut, public domain;
gravel, CC0; 2 mm per pixel, period 1.024 m), with ideal gyro samples at 400 Hz and the true
attitude. VisionFlowEstimator runs with its defaults (210 points, 30 deg aperture, LK 17x17, 4
pyramid levels) and cv2.setNumThreads(1).

Truth over each frame interval [t1, t2] (exact for constant w, see flow_model (D1), (D2)):
    w_z = -ln(h2 / h1) / dt,   w_xy = (r_xy(t2) - r_xy(t1)) / dt / hbar,
    hbar = (h1 - h2) / ln(h1 / h2) (logarithmic mean height), r = relative position to the deck.

Reported: RMSE and bias of each component of w per case (FAILED frames excluded and counted),
bias of w_z as a percentage of the mean w_z on the descents, the largest flow (px/frame) tracked
(a lateral acceleration ramp, warm tracking with the estimator's prediction, and cold first
pairs at constant speed), and the per-frame cost of rendering and of track + fit.

    .venv/bin/python -m bench.flow_accuracy [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from services.camera_renderer.render import Renderer
from services.camera_renderer.texture import Texture, default_texture, load_texture
from services.camera_renderer.trajectory import Trajectory
from services.flow_estimator.estimator import FlowStatus, VisionFlowEstimator

TEXTURE_DIR = Path(__file__).resolve().parent / "textures"
FRAME_RATE = 30.0
IMU_RATE = 400.0
DEG = math.pi / 180.0

GOALS = {
    "wz_rmse_max": 0.003,  # 1/s
    "wz_bias_pct_max": 1.5,  # % of w_z
    "wxy_rmse_max": 0.002,  # 1/s
    "max_flow_px_min": 60.0,  # px/frame
    "track_fit_fps_min": 300.0,
}


@dataclass(frozen=True)
class Case:
    name: str
    texture: str
    traj: Trajectory
    n_frames: int
    note: str


def _cases(quick: bool) -> list[Case]:
    att10: dict[str, Any] = {"roll_amp": 10 * DEG, "pitch_amp": 10 * DEG, "att_freq": 1.8}  # |Omega| ~ 2 rad/s
    small_att: dict[str, Any] = {"roll_amp": 3 * DEG, "pitch_amp": 3 * DEG, "att_freq": 0.5}
    n = 30 if quick else 90
    board = [
        Case("hover_0.3m", "board", Trajectory(h0=0.3, xy_amp=(0.01, 0.01), xy_freq=0.5, **small_att), n,
             "hover at 0.3 m, small drift and tilt"),
        Case("hover_1m", "board", Trajectory(h0=1.0, xy_amp=(0.03, 0.03), xy_freq=0.5, **small_att), n,
             "hover at 1 m"),
        Case("hover_3m", "board", Trajectory(h0=3.0, xy_amp=(0.1, 0.1), xy_freq=0.5, **small_att), n,
             "hover at 3 m"),
        Case("lateral_0.3m", "board", Trajectory(h0=0.3, v_xy=(0.3, -0.15)), n, "1 1/s lateral at 0.3 m"),
        Case("lateral_1m", "board", Trajectory(h0=1.0, v_xy=(1.0, 0.5)), n, "1 1/s lateral at 1 m"),
        Case("lateral_3m", "board", Trajectory(h0=3.0, v_xy=(3.0, -1.5)), n, "1 1/s lateral at 3 m"),
        Case("descent_3m_w0.1", "board", Trajectory(h0=3.0, wz=0.1), n, "w_z = 0.1 (paper's w*) from 3 m"),
        Case("descent_1m_w0.5", "board", Trajectory(h0=1.0, wz=0.5), n, "w_z = 0.5 from 1 m down to 0.3 m"),
        Case("descent_3m_w1", "board", Trajectory(h0=3.0, wz=1.0), n, "w_z = 1 from 3 m down to 0.3 m"),
        Case("attitude_1m", "board", Trajectory(h0=1.0, v_xy=(0.2, 0.1), **att10), n,
             "roll/pitch 10 deg at 1.8 Hz (2 rad/s)"),
        Case("yaw_2rad_1.5m", "board", Trajectory(h0=1.5, yaw_rate=2.0, v_xy=(0.3, 0.0)), n,
             "yaw 2 rad/s at 1.5 m"),
        Case("combined_descent", "board",
             Trajectory(h0=2.5, wz=0.3, v_xy=(0.5, -0.3), yaw_rate=0.5, deck_amp=(0.3, 0.1, 0.1),
                        deck_freq=0.3, **att10), n,
             "w_z 0.3 from 2.5 m, lateral, 10 deg / 2 rad/s attitude, yaw, moving deck"),
        Case("deck_heave_1m", "board",
             Trajectory(h0=1.0, h_amp=0.1, h_freq=0.3, xy_amp=(0.3, 0.1), xy_freq=0.2,
                        deck_amp=(0.3, 0.1, 0.1), deck_freq=0.3, **small_att), n,
             "hover over a deck heaving 0.1 m at 0.3 Hz and swaying (Section V/VI)"),
    ]  # fmt: skip
    photo: list[Case] = []
    for tex in ("astronaut", "gravel"):
        photo += [
            Case(f"{tex}_hover_1m", tex, Trajectory(h0=1.0, xy_amp=(0.03, 0.03), xy_freq=0.5, **small_att), n,
                 "hover at 1 m"),
            Case(f"{tex}_lateral_1m", tex, Trajectory(h0=1.0, v_xy=(1.0, 0.5)), n, "1 1/s lateral at 1 m"),
            Case(f"{tex}_descent_2m_w0.5", tex, Trajectory(h0=2.0, wz=0.5), n, "w_z = 0.5 from 2 m to 0.45 m"),
            Case(f"{tex}_descent_1m_w0.3", tex, Trajectory(h0=1.0, wz=0.3), n, "w_z = 0.3 from 1 m to 0.41 m"),
            Case(f"{tex}_attitude_1m", tex, Trajectory(h0=1.0, v_xy=(0.2, 0.1), **att10), n,
                 "roll/pitch 10 deg at 1.8 Hz"),
        ]  # fmt: skip
    board = [_within_heights(c) for c in board]
    photo = [_within_heights(c) for c in photo]
    if quick:
        keep = {"hover_1m", "lateral_1m", "descent_1m_w0.5", "attitude_1m", "combined_descent"}
        board = [c for c in board if c.name in keep]
        photo = [c for c in photo if c.name.startswith("astronaut") and "descent" in c.name]
    return board + photo


def _within_heights(case: Case, h_min: float = 0.3, h_max: float = 3.0) -> Case:
    """Cut a case where the height leaves [h_min, h_max] (the specified operating range)."""
    n = 0
    while n < case.n_frames and h_min - 1e-9 <= case.traj.height(n / FRAME_RATE) <= h_max + 0.2:
        n += 1
    return Case(case.name, case.texture, case.traj, n, case.note)


def _textures() -> dict[str, Texture]:
    return {
        "board": default_texture(0),
        "astronaut": load_texture(TEXTURE_DIR / "astronaut.png", 0.002, name="astronaut"),
        "gravel": load_texture(TEXTURE_DIR / "gravel.png", 0.002, name="gravel"),
    }


def _run_sequence(renderer: Renderer, traj: Trajectory, n_frames: int) -> dict[str, Any]:
    est = VisionFlowEstimator(renderer.intrinsics())
    errs, truths, status, flow_px = [], [], [], []
    render_s, track_s, render_cpu, track_cpu = [], [], [], []
    for fr in traj.frames(n_frames, FRAME_RATE, IMU_RATE):
        t0, c0 = time.perf_counter(), time.thread_time()
        img = renderer.render(fr.position, fr.quaternion, fr.deck, fr.index)
        t1, c1 = time.perf_counter(), time.thread_time()
        res = est.process(img, fr.t, fr.gyro, fr.quaternion)
        t2, c2 = time.perf_counter(), time.thread_time()
        render_s.append(t1 - t0)
        render_cpu.append(c1 - c0)
        if res is None:
            continue
        track_s.append(t2 - t1)
        track_cpu.append(c2 - c1)
        assert fr.w_true is not None
        status.append(int(res.status))
        truths.append(fr.w_true)
        errs.append(res.w - fr.w_true if res.valid else np.full(3, np.nan))
        if res.valid:
            flow_px.append(float(np.nanmedian(np.linalg.norm(res.flow, axis=1))))
    return {
        "err": np.array(errs),
        "truth": np.array(truths),
        "status": np.array(status),
        "render_s": np.array(render_s),
        "track_s": np.array(track_s),
        "render_cpu": np.array(render_cpu),
        "track_cpu": np.array(track_cpu),
        "flow_px": np.array(flow_px),
    }


def _stats(seq: dict[str, Any]) -> dict[str, Any]:
    err, truth, st = seq["err"], seq["truth"], seq["status"]
    ok = np.all(np.isfinite(err), axis=1)
    e = err[ok]
    out: dict[str, Any] = {
        "n_pairs": len(st),
        "n_ok": int(np.sum(st == FlowStatus.OK)),
        "n_degraded": int(np.sum(st == FlowStatus.DEGRADED)),
        "n_failed": int(np.sum(st == FlowStatus.FAILED)),
    }
    if len(e):
        rmse = np.sqrt(np.mean(e * e, axis=0))
        bias = np.mean(e, axis=0)
        mean_wz = float(np.mean(truth[ok, 2]))
        out.update(
            rmse={"x": float(rmse[0]), "y": float(rmse[1]), "z": float(rmse[2])},
            bias={"x": float(bias[0]), "y": float(bias[1]), "z": float(bias[2])},
            mean_true={"x": float(np.mean(truth[ok, 0])), "y": float(np.mean(truth[ok, 1])), "z": mean_wz},
            wz_bias_pct=float(100.0 * bias[2] / mean_wz) if abs(mean_wz) >= 0.05 else None,
            median_flow_px=float(np.median(seq["flow_px"])) if len(seq["flow_px"]) else None,
        )
    return out


def _holds(err: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-pair: valid and |w error| <= 3 % of |w| + 0.003 1/s."""
    ok = np.all(np.isfinite(err), axis=1)
    tol = 0.03 * np.linalg.norm(truth, axis=1) + 0.003
    return ok & (np.linalg.norm(np.where(ok[:, None], err, 0.0), axis=1) <= tol)


def _flow_px_per_frame(w_lat: float, fx: float) -> float:
    return w_lat * fx / FRAME_RATE


def flow_sweep(renderer: Renderer, quick: bool) -> dict[str, Any]:
    """Largest lateral flow tracked: warm (acceleration ramp) and cold (first pair) at h = 1 m."""
    fx = renderer.intrinsics().fx
    h = 1.0
    out: dict[str, Any] = {"height_m": h, "warm": {}, "cold": {}}
    # Warm: flow grows by ~1.7 px/frame per frame up to 200 px/frame; the estimator predicts from
    # its previous estimate. The held flow is the last before the first pair that does not hold.
    v_max = 200.0 * FRAME_RATE / fx * h
    t_ramp = 4.0
    for label, direction in (("image_y", (1.0, 0.0)), ("image_x", (0.0, 1.0)), ("diagonal", (0.7071, 0.7071))):
        if quick and label != "image_y":
            continue
        a = v_max / t_ramp
        traj = Trajectory(h0=h, acc_xy=(a * direction[0], a * direction[1]))
        seq = _run_sequence(renderer, traj, int(t_ramp * FRAME_RATE))
        flows = _flow_px_per_frame(1.0, fx) * np.linalg.norm(seq["truth"][:, :2], axis=1)
        held = _holds(seq["err"], seq["truth"])
        first_bad = int(np.argmin(held)) if not np.all(held) else len(held)
        out["warm"][label] = {
            "max_flow_px": float(flows[first_bad - 1]) if first_bad > 0 else 0.0,
            "first_failure_flow_px": float(flows[first_bad]) if first_bad < len(held) else None,
        }
    # Cold: a single pair at constant speed, no prediction of the translation.
    steps = [10, 20, 30, 40, 50, 60, 70, 80, 90, 100] if not quick else [20, 40, 60, 80]
    cold = {}
    for px in steps:
        v = px * FRAME_RATE / fx * h
        seq = _run_sequence(renderer, Trajectory(h0=h, v_xy=(v, 0.0)), 2)
        cold[str(px)] = bool(_holds(seq["err"], seq["truth"])[0])
    max_cold = 0
    for px in steps:
        if not cold[str(px)]:
            break
        max_cold = px
    out["cold"] = {"max_flow_px": float(max_cold), "by_flow_px": cold}
    out["max_flow_px"] = min(v["max_flow_px"] for v in out["warm"].values())
    return out


def _timing(seqs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per-frame cost: CPU time of the calling thread (what one core spends, insensitive to other
    processes on the machine) and wall time."""
    out: dict[str, Any] = {}
    for stage in ("render", "track"):
        wall = np.concatenate([s[f"{stage}_s"] for s in seqs]) * 1e3
        cpu = np.concatenate([s[f"{stage}_cpu"] for s in seqs]) * 1e3
        key = "render" if stage == "render" else "track_fit"
        out[key] = {
            "cpu_ms_mean": float(np.mean(cpu)),
            "cpu_ms_median": float(np.median(cpu)),
            "wall_ms_median": float(np.median(wall)),
            "wall_ms_p90": float(np.percentile(wall, 90)),
            "fps_cpu_mean": float(1e3 / np.mean(cpu)),
            "n_frames": len(cpu),
        }
    return out


def run(out_dir: Path, quick: bool = False) -> dict[str, Any]:
    """Run the benchmark, write ``flow_accuracy.json`` and ``flow_accuracy.md`` into ``out_dir``."""
    cv2.setNumThreads(1)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    textures = _textures()
    renderers = {k: Renderer(texture=tex, seed=0) for k, tex in textures.items()}
    cases_out: dict[str, Any] = {}
    seqs = []
    for case in _cases(quick):
        seq = _run_sequence(renderers[case.texture], case.traj, case.n_frames)
        seqs.append(seq)
        st = _stats(seq)
        st.update(texture=case.texture, note=case.note, trajectory=asdict(case.traj))
        cases_out[case.name] = st
    sweep = flow_sweep(renderers["board"], quick)
    timing = _timing(seqs)

    def worst(tex_filter: str, key: str, comp: str) -> float:
        vals = [
            c[key][comp]
            for c in cases_out.values()
            if key in c and (c["texture"] == "board") == (tex_filter == "board")
        ]
        return float(max(abs(v) for v in vals)) if vals else float("nan")

    summary: dict[str, Any] = {}
    for group in ("board", "photo"):
        bias_pct = [
            abs(c["wz_bias_pct"])
            for c in cases_out.values()
            if c.get("wz_bias_pct") is not None and (c["texture"] == "board") == (group == "board")
        ]
        summary[group] = {
            "wz_rmse_max": worst(group, "rmse", "z"),
            "wx_rmse_max": worst(group, "rmse", "x"),
            "wy_rmse_max": worst(group, "rmse", "y"),
            "wz_bias_pct_max": float(max(bias_pct)) if bias_pct else None,
            "n_failed": int(
                sum(c["n_failed"] for c in cases_out.values() if (c["texture"] == "board") == (group == "board"))
            ),
        }
    b = summary["board"]
    goals = {
        "wz_rmse": {"goal": GOALS["wz_rmse_max"], "reached": b["wz_rmse_max"],
                    "met": b["wz_rmse_max"] <= GOALS["wz_rmse_max"]},
        "wz_bias_pct": {"goal": GOALS["wz_bias_pct_max"], "reached": b["wz_bias_pct_max"],
                        "met": b["wz_bias_pct_max"] is not None and b["wz_bias_pct_max"] <= GOALS["wz_bias_pct_max"]},
        "wxy_rmse": {"goal": GOALS["wxy_rmse_max"], "reached": max(b["wx_rmse_max"], b["wy_rmse_max"]),
                     "met": max(b["wx_rmse_max"], b["wy_rmse_max"]) <= GOALS["wxy_rmse_max"]},
        "max_flow_px": {"goal": GOALS["max_flow_px_min"], "reached": sweep["max_flow_px"],
                        "met": sweep["max_flow_px"] >= GOALS["max_flow_px_min"]},
        "track_fit_fps": {"goal": GOALS["track_fit_fps_min"], "reached": timing["track_fit"]["fps_cpu_mean"],
                          "met": timing["track_fit"]["fps_cpu_mean"] >= GOALS["track_fit_fps_min"]},
    }  # fmt: skip
    result = {
        "quick": quick,
        "setup": {
            "image": [renderers["board"].camera.width, renderers["board"].camera.height],
            "fov_deg": 30.0,
            "frame_rate_hz": FRAME_RATE,
            "imu_rate_hz": IMU_RATE,
            "n_points": 210,
            "blur_sigma_px": renderers["board"].blur_sigma_px,
            "noise_std": renderers["board"].noise_std,
            "textures": {k: v.name for k, v in textures.items()},
            "opencv": cv2.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
            "machine": platform.machine(),
            "cv2_threads": 1,
        },
        "goals": goals,
        "summary": summary,
        "cases": cases_out,
        "flow_sweep": sweep,
        "timing": timing,
    }
    (out_dir / "flow_accuracy.json").write_text(json.dumps(result, indent=2))
    (out_dir / "flow_accuracy.md").write_text(_markdown(result))
    return result


def _fmt(v: float | None, scale: float = 1e3, digits: int = 2) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    return f"{v * scale:.{digits}f}"


def _markdown(r: dict[str, Any]) -> str:
    lines = [
        "# Vision flow accuracy (w of eq 6)",
        "",
        "320x240, 30 deg, 30 Hz, 210 points, LK 17x17 / 4 levels, defocus 1 px, noise 1 grey level, gyro 400 Hz.",
        "Errors in 1e-3 1/s. Truth per frame interval: w_z = -ln(h2/h1)/dt, w_xy = mean relative velocity /"
        " logarithmic-mean height.",
        "",
        "## Goals",
        "",
        "| goal | target | reached | met |",
        "| --- | --- | --- | --- |",
    ]
    for k, g in r["goals"].items():
        reached = g["reached"]
        lines.append(f"| {k} | {g['goal']} | {reached if reached is None else round(reached, 5)} | {g['met']} |")
    lines += [
        "",
        "## Cases",
        "",
        "| case | texture | pairs | OK/DEG/FAIL | RMSE x | RMSE y | RMSE z | bias x | bias y | bias z | mean w_z |"
        " bias z % | median flow px | note |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, c in r["cases"].items():
        if "rmse" not in c:
            lines.append(f"| {name} | {c['texture']} | {c['n_pairs']} | all failed | | | | | | | | | | {c['note']} |")
            continue
        pct = "-" if c["wz_bias_pct"] is None else f"{c['wz_bias_pct']:+.2f}"
        lines.append(
            f"| {name} | {c['texture']} | {c['n_pairs']} | {c['n_ok']}/{c['n_degraded']}/{c['n_failed']} | "
            f"{_fmt(c['rmse']['x'])} | {_fmt(c['rmse']['y'])} | {_fmt(c['rmse']['z'])} | "
            f"{_fmt(c['bias']['x'])} | {_fmt(c['bias']['y'])} | {_fmt(c['bias']['z'])} | "
            f"{c['mean_true']['z']:.3f} | {pct} | {_fmt(c['median_flow_px'], 1.0, 1)} | {c['note']} |"
        )
    s = r["flow_sweep"]
    lines += ["", "## Largest flow tracked (h = 1 m, lateral)", ""]
    for k, v in s["warm"].items():
        ff = v["first_failure_flow_px"]
        end = "no failure up to the end of the ramp" if ff is None else f"first failure at {ff:.1f} px/frame"
        lines.append(f"- warm ramp along {k}: held up to {v['max_flow_px']:.1f} px/frame ({end})")
    lines.append(f"- cold first pair (no prediction of the translation): up to {s['cold']['max_flow_px']:.0f} px/frame")
    lines += [
        "",
        "## Cost per frame (one core, cv2.setNumThreads(1))",
        "",
        "CPU time of the calling thread (insensitive to other load on the machine) and wall time.",
        "",
        "| stage | CPU ms mean | CPU ms median | wall ms median | wall ms p90 | frames/s (CPU mean) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for key, label in (("render", "render"), ("track_fit", "track + fit")):
        t = r["timing"][key]
        lines.append(
            f"| {label} | {t['cpu_ms_mean']:.3f} | {t['cpu_ms_median']:.3f} | {t['wall_ms_median']:.3f} |"
            f" {t['wall_ms_p90']:.3f} | {t['fps_cpu_mean']:.0f} |"
        )
    lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rig experiment flow-accuracy", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("runs/flow_accuracy"))
    ap.add_argument("--quick", action="store_true", help="fewer frames and cases (about 3 s)")
    args = ap.parse_args(argv)
    res = run(args.out, args.quick)
    print((args.out / "flow_accuracy.md").read_text())
    print(json.dumps(res["goals"], indent=2))
    return 0 if all(g.get("met", True) for g in res["goals"].values() if isinstance(g, dict)) else 1


if __name__ == "__main__":
    raise SystemExit(main())
