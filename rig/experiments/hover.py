"""hover: Theorem 3.1, the PI hover of eq 8 on the flow over a deck that moves laterally.

For a constant disturbance Delta the height converges to d_inf = d0 exp(-Delta_z / k_I) (eq 11;
NED, Delta_z > 0 pushes down) and the velocity relative to the deck to zero.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from protocol.topics import DECK_ODOM, VEHICLE_ODOM
from rig.experiments.common import pyplot, run_simple
from rig.record.analysis import height_series, messages, odom_series, relative_position

BASE = [
    "vehicle.disturbance=[0.2, -0.1, 0.3]", "vehicle.initial_position=[0.0, 0.0, -2.0]",
    "deck.vertical=[]",
    "deck.lateral=[{axis=\"y\", amplitude=0.3, frequency_hz=0.05, phase=0.0, start=0.0, stop=40.0, ramp=5.0},"
    " {axis=\"x\", velocity=0.1, start=5.0, stop=25.0, ramp=3.0}]",
    "flow.mode=oracle", "flow.noise=0.0", "scenario.land_at=-1", "run.duration=120",
]


def predicted_d_inf(cfg: dict[str, Any], d0: float) -> float:
    return d0 * math.exp(-cfg["vehicle"]["disturbance"][2] / cfg["controller"]["hover"]["ki"])  # eq 11


def analyse(out: Path, cfg: dict[str, Any]) -> dict[str, Any]:
    rec = out / "rig.mcap"
    vehicle, deck = messages(rec, VEHICLE_ODOM), messages(rec, DECK_ODOM)
    h = height_series(vehicle, deck)
    vs, ds = odom_series(vehicle), odom_series(deck)
    d0 = float(h.values[0, 0])
    d_inf = predicted_d_inf(cfg, d0)
    tail = h.t >= h.t[-1] - 5.0
    d_end = float(h.values[tail, 0].mean())
    dvx = vs.values[:, 3] - np.interp(vs.t, ds.t, ds.values[:, 3])
    dvy = vs.values[:, 4] - np.interp(vs.t, ds.t, ds.values[:, 4])
    speed = np.hypot(dvx, dvy)
    rel = relative_position(vehicle, deck)
    result = {"d0": d0, "d_inf_predicted": d_inf, "d_end_measured": d_end,
              "d_inf_error": (d_end - d_inf) / d_inf,
              "horizontal_speed_end": float(speed[tail].max()),
              "vertical_speed_end": float(np.abs(vs.values[tail, 5]).max()),
              "relative_position_end": [float(x) for x in rel.values[-1]]}
    plot(out / "hover.png", h.t, h.values[:, 0], d_inf, rel, speed)
    return result


def plot(path: Path, t: np.ndarray, h: np.ndarray, d_inf: float, rel: Any, speed: np.ndarray) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    axes[0].plot(t, h, label="d = h")
    axes[0].axhline(d_inf, color="r", ls="--", label=f"d_inf = d0 exp(-Delta_z/k_I) = {d_inf:.4f} m")
    axes[0].set_ylabel("height (m)")
    axes[0].legend(fontsize=8)
    axes[0].set_title("Hover with controller (8) over a laterally moving deck (Theorem 3.1)")
    axes[1].plot(rel.t, rel.values[:, 0], label="x - x_G")
    axes[1].plot(rel.t, rel.values[:, 1], label="y - y_G")
    axes[1].set_ylabel("relative position (m)")
    axes[1].legend(fontsize=8)
    axes[2].semilogy(t, np.maximum(speed, 1e-9), label="|v_xy - v_deck,xy|")
    axes[2].set_ylabel("speed (m/s)")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    return run_simple("hover", __doc__ or "", argv, BASE, analyse, lambda r: (
        f"d_inf {r['d_end_measured']:.5f} m vs predicted {r['d_inf_predicted']:.5f} m "
        f"({100 * r['d_inf_error']:+.3f}%), horizontal speed at the end {1e3 * r['horizontal_speed_end']:.4f} mm/s"))
